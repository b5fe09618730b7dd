"""Import folders of camera images as recordings.

:func:`import_image_folder` takes any folder of grayscale images in capture
order with the rig's calibration and pattern specification;
:func:`import_bsc_hand` knows the layout of the bsc-hand captures
(shared/data/bsc-hand: GeyouZhang/BSC, ECCV 2024), a hand under a
continuously looping four-step sequence.

bsc-hand's phase convention. The authors compute the wrapped phase of the
window of frames ``i .. i+3`` as ``pi + atan2(-(I1 - I3), -(I0 - I2))`` and add
``(i mod 4) pi / 2``. With ``I_k = A + B cos(phi - k pi / 2)`` the first part is
exactly ``phi``, so frame ``n`` shows ``A + B cos(Phi - n pi / 2)``: in
facetrack's convention ``I = A + B cos(Phi + delta)`` pattern ``n % 4`` has the
shift ``delta = -(n % 4) pi / 2``. Their phase grows with the projector column
(checked against the projection matrices: along a camera row the wrapped phase
advances by 0.107 rad/px where ``2 pi / pitch * du/dx`` predicts 0.118), so
``Phi = 2 pi u / pitch`` with 28.5 periods across the 1280 columns, as
:class:`rig.patterns.PatternSpec` has it. The patterns carry no marker.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np

from rig.calibration import Calibration, from_projection_matrices
from rig.devices import Frame
from rig.image_files import read_gray
from rig.patterns import Orientation, PatternSpec
from rig.record.recording import Recorder, RecordingError

__all__ = ["import_image_folder", "import_bsc_hand", "bsc_hand_spec", "bsc_hand_calibration",
           "BSC_HAND_CAMERA_SIZE", "BSC_HAND_PROJECTOR_SIZE", "BSC_HAND_DEPTH_RANGE_WORLD"]

BSC_HAND_CAMERA_SIZE = (640, 480)
BSC_HAND_PROJECTOR_SIZE = (1280, 800)
#: z range (mm) of the authors' world frame where they reconstruct (data README)
BSC_HAND_DEPTH_RANGE_WORLD = (-110.0, 20.0)


def _natural_key(path: Path):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def import_image_folder(folder: str | os.PathLike, calibration: Calibration, spec: PatternSpec,
                        out_path: str | os.PathLike, *, pattern: str = "*.png", frame_rate_hz: float = 120.0,
                        first_pattern: int = 0, exposure_us: float = math.nan, settings: dict | None = None,
                        overwrite: bool = False) -> Path:
    """Write a recording from a folder of camera images in capture order.

    Parameters
    ----------
    folder : folder of images (sorted by name, numbers in the names compared as numbers).
    calibration : Calibration of the rig; the images must be of its camera size.
    spec : PatternSpec the projector showed, the first image showing pattern ``first_pattern``
        and each next image the next pattern of the cycle.
    out_path : recording to write.
    pattern : glob of the image files in ``folder``.
    frame_rate_hz : float > 0, the capture rate: image ``i`` gets the timestamp ``i / frame_rate_hz`` s.
    first_pattern : int, pattern index of the first image; image ``i`` gets the trigger index
        ``i + first_pattern`` (so that ``trigger_index % n_patterns`` is its pattern).
    exposure_us : float, µs, the exposure if known (NaN: unknown).
    settings : dict, added to the recording's rig settings.
    overwrite : replace an existing ``out_path``.

    Returns
    -------
    Path of the recording (``host_time`` is NaN: the frames never went through a live host).

    Raises
    ------
    RecordingError
        No such folder, no images, unreadable or colour images, images of different sizes or of
        another size than the calibration's, or a recording that can't be written.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise RecordingError(f"image folder {folder}: no such folder")
    if not (frame_rate_hz > 0 and math.isfinite(frame_rate_hz)):
        raise ValueError(f"frame_rate_hz: expected a positive rate (Hz), got {frame_rate_hz}")
    if isinstance(first_pattern, bool) or not isinstance(first_pattern, int) or not 0 <= first_pattern < spec.n_patterns:
        raise ValueError(f"first_pattern: expected an integer in [0, {spec.n_patterns}), got {first_pattern!r}")
    paths = sorted((p for p in folder.glob(pattern) if p.is_file()), key=_natural_key)
    if not paths:
        raise RecordingError(f"image folder {folder}: no files match {pattern!r}")
    first = read_gray(paths[0], RecordingError)
    w, h = calibration.camera_size
    if first.shape != (h, w):
        raise RecordingError(f"image {paths[0]}: the calibration is for a {w}x{h} camera, got "
                             f"{first.shape[1]}x{first.shape[0]}")
    info = {"source": "image folder", "folder": str(folder.resolve()), "pattern": pattern,
            "files": [p.name for p in paths], "frame_rate_hz": frame_rate_hz, "first_pattern": first_pattern,
            "timestamps": "i / frame_rate_hz", **(settings or {})}
    out_path = Path(out_path)
    rec = Recorder(out_path, calibration, spec, info, overwrite=overwrite, dtype=first.dtype, flush_interval_s=None)
    try:
        for i, p in enumerate(paths):
            image = first if i == 0 else read_gray(p, RecordingError)
            if image.shape != first.shape or image.dtype != first.dtype:
                raise RecordingError(f"image {p}: expected {first.shape[1]}x{first.shape[0]} {first.dtype} like "
                                     f"{paths[0].name}, got {image.shape[1]}x{image.shape[0]} {image.dtype}")
            t = i + first_pattern
            rec.write(Frame(image=image, trigger_index=t, timestamp=i / frame_rate_hz,
                            exposure_us=float(exposure_us), pattern_index=t % spec.n_patterns),
                      host_time=math.nan)
    except BaseException:
        rec.abort()
        out_path.unlink(missing_ok=True)  # half a folder is no recording of it
        raise
    rec.close()
    return out_path


def bsc_hand_spec() -> PatternSpec:
    """The bsc-hand projector sequence: four steps of -pi/2 (facetrack's convention), 28.5 periods over 1280 px."""
    w, h = BSC_HAND_PROJECTOR_SIZE
    return PatternSpec(width=w, height=h, pitch=w / 28.5, orientation=Orientation.vertical,
                       shifts=tuple(-k * math.pi / 2 for k in range(4)), marker=None)


#: The authors' camera matrix maps to 1-based (MATLAB) pixel coordinates; OpenCV's pixel centres are 0-based.
_ONE_BASED_TO_OPENCV = np.array([[1.0, 0.0, -1.0], [0.0, 1.0, -1.0], [0.0, 0.0, 1.0]])


def bsc_hand_calibration(folder: str | os.PathLike) -> Calibration:
    """The bsc-hand rig from its ``projection_matrices.json`` (camera1, projector; no lens distortion).

    The camera's matrix is moved from the authors' 1-based pixel coordinates to OpenCV's 0-based ones;
    the projector's coordinate is the authors' ``Phi / 2 pi * 1280 / 28.5``, facetrack's ``Phi * pitch / 2 pi``.
    """
    path = Path(folder) / "projection_matrices.json"
    if not path.is_file():
        raise RecordingError(f"bsc-hand folder {folder}: no projection_matrices.json")
    try:
        m = json.loads(path.read_text())
        camera = _ONE_BASED_TO_OPENCV @ np.asarray(m["camera1"], dtype=np.float64)
        return from_projection_matrices(camera, m["projector"], BSC_HAND_CAMERA_SIZE, BSC_HAND_PROJECTOR_SIZE)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{path}: expected a JSON object with 3x4 matrices camera1 and projector ({exc})") from exc


def import_bsc_hand(folder: str | os.PathLike, out_path: str | os.PathLike, *, frame_rate_hz: float = 100.0,
                    overwrite: bool = False) -> Path:
    """Import the bsc-hand captures (``folder`` holds ``camera1/`` and ``projection_matrices.json``).

    The recording's spec is :func:`bsc_hand_spec` (n_patterns 4): decode it with a sliding window of
    three frames (``SetAssembler(4, spec.shifts, "sliding", window=3)``), each window's shifts known.
    The dataset doesn't give its frame rate: the timestamps are nominal, ``i / frame_rate_hz``.
    """
    folder = Path(folder)
    if not (folder / "camera1").is_dir():
        raise RecordingError(f"bsc-hand folder {folder}: no camera1/ folder of frames")
    calibration = bsc_hand_calibration(folder)
    return import_image_folder(
        folder / "camera1", calibration, bsc_hand_spec(), out_path, pattern="*.png", frame_rate_hz=frame_rate_hz,
        overwrite=overwrite,
        settings={"source": "bsc-hand (GeyouZhang/BSC, ECCV 2024)", "sequence": (
            "continuously looping 4-step sequence, the phase shift advancing by pi/2 per frame; frame n shows "
            "A + B cos(Phi - n pi/2)"), "window": 3, "mode": "sliding",
            "depth_range_world_mm": list(BSC_HAND_DEPTH_RANGE_WORLD), "timestamps": "nominal"})
