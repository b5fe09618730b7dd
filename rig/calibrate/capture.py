"""Captures of the target and the projector coordinates of its corners.

Following Zhang & Huang (2006), the projector "captures" the target too: the
absolute phase of vertical fringes gives each camera pixel's projector column
``u``, that of horizontal fringes its projector row ``v``, so every corner
found in the camera image has a known projector pixel, and the projector is
calibrated like a second camera.

The absolute phase comes from **temporal (hierarchical) unwrapping** of
several fringe pitches per direction (by default 1536, 384, 96 and 24
projector pixels, three phase steps each), pixel by pixel:

* the coarsest pitch is longer than the projector, so its phase is absolute
  as it is (no fringe order);
* each finer level takes the fringe order that brings its wrapped phase
  nearest to the coarser absolute phase times the pitch ratio (4 by default:
  a coarse phase error up to ``pi / 4`` rad is tolerated).

No marker and no calibration are needed (the decoder's marker search walks
the marker's epipolar line, which a rig yet to be calibrated doesn't know),
and no spatial unwrapping (whose cuts at brightness steps would split the
printed board into one piece per square).

The capture sequence of one pose is ``sequence(patterns)``: for the vertical
direction, then the horizontal one, each pitch from the finest to the
coarsest, the phase shifts in order. A folder of captures holds one
sub-folder per pose, the camera images in that order named ``00.png``,
``01.png``, ... (24 images by default); :func:`calibration_pattern_images`
gives the projector images of the same sequence.

The texture image in which the corners are found is the mean ``A + B`` of all
the sets (the image under full white, with the noise averaged down).

References
----------
S. Zhang, P. S. Huang, *Novel method for structured light system calibration*,
Optical Engineering 45(8), 083601, 2006.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, NamedTuple

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from rig.calibrate.target import ChArUcoTarget, detect_target, read_model
from rig.calibration import CalibrationError
from rig.decode.errors import DecodeError
from rig.decode.fringe import analyze_fringes, as_image_stack, default_saturation_level
from rig.image_files import read_gray_stack
from rig.patterns import Orientation, PatternSpec, fringe_patterns

__all__ = [
    "CaptureError",
    "CalibrationPatterns",
    "load_patterns",
    "sequence",
    "calibration_pattern_images",
    "ProjectorCoordinates",
    "projector_coordinates",
    "map_to_projector",
    "PoseStatus",
    "PoseMeasurement",
    "PoseCapture",
    "measure_pose",
    "load_captures",
    "save_captures",
]


class CaptureError(CalibrationError):
    """Captures that can't be used (a folder, image count or image size that doesn't fit)."""


class CalibrationPatterns(BaseModel):
    """The fringe sets projected at each target pose."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width: Annotated[int, Field(gt=0, le=8192, description="projector width, pixels")] = 912
    height: Annotated[int, Field(gt=0, le=8192, description="projector height, pixels")] = 1140
    pitches: tuple[float, ...] = Field((24.0, 96.0, 384.0, 1536.0), description=(
        "fringe pitches, projector pixels, finest first; the coarsest must exceed the projector's width "
        "and height, each at most 6 times the previous"))
    shifts: tuple[float, ...] = Field((-2 * math.pi / 3, 0.0, 2 * math.pi / 3), description="phase shifts, rad")
    bit_depth: Annotated[int, Field(ge=1, le=8)] = 8
    offset: Annotated[float, Field(ge=0.0, le=1.0)] = 0.5
    modulation: Annotated[float, Field(gt=0.0, le=0.5)] = 0.5

    @model_validator(mode="after")
    def _check(self) -> "CalibrationPatterns":
        p = self.pitches
        if len(p) < 1 or any(not (x >= 3 and math.isfinite(x)) for x in p):
            raise ValueError(f"pitches: expected one or more pitches >= 3 px, got {list(p)}")
        if any(b <= a or b > 6 * a for a, b in zip(p, p[1:])):
            raise ValueError(f"pitches: expected increasing pitches, each at most 6 times the previous, got {list(p)}")
        extent = max(self.width, self.height)
        if p[-1] < 1.1 * extent:
            raise ValueError(f"pitches: the coarsest pitch must exceed the projector's extent by 10% "
                             f"({1.1 * extent:g} px) to be absolute, got {p[-1]:g}")
        # reuse PatternSpec's own checks of the shifts and levels
        self.spec(Orientation.vertical, p[0])
        return self

    def spec(self, orientation: Orientation, pitch: float) -> PatternSpec:
        """The PatternSpec (no marker) of one set."""
        return PatternSpec(width=self.width, height=self.height, pitch=pitch, shifts=self.shifts,
                           orientation=orientation, bit_depth=self.bit_depth, offset=self.offset,
                           modulation=self.modulation, marker=None)

    @property
    def n_images(self) -> int:
        """Camera images per pose."""
        return 2 * len(self.pitches) * len(self.shifts)


def load_patterns(path: str | Path | None) -> CalibrationPatterns:
    """Read the calibration patterns (JSON or YAML with the fields of CalibrationPatterns); ``None``
    gives the default."""
    return read_model(CalibrationPatterns, path, "calibration patterns", CaptureError)


def sequence(patterns: CalibrationPatterns) -> list[PatternSpec]:
    """The sets of one pose, in capture order: vertical then horizontal, finest pitch first."""
    return [patterns.spec(o, p) for o in (Orientation.vertical, Orientation.horizontal) for p in patterns.pitches]


def calibration_pattern_images(patterns: CalibrationPatterns) -> np.ndarray:
    """(n_images, height, width) uint8: the projector images of one pose, in capture order."""
    return np.concatenate([fringe_patterns(s) for s in sequence(patterns)])


class ProjectorCoordinates(NamedTuple):
    """Per camera pixel: the projector pixel it sees, from the absolute phase in both directions.

    Attributes
    ----------
    u : (H, W) float64, projector column (vertical fringes), pixels; NaN where invalid
    v : (H, W) float64, projector row (horizontal fringes), pixels; NaN where invalid
    texture : (H, W) float32, DN, mean ``A + B`` of all sets (fringe-free image)
    modulation_u, modulation_v : (H, W) float32, DN, ``B`` of the finest vertical / horizontal set
    """

    u: np.ndarray
    v: np.ndarray
    texture: np.ndarray
    modulation_u: np.ndarray
    modulation_v: np.ndarray


def _absolute_phase(analyses, pitches, extent: float, max_residual: float):
    """Hierarchical unwrapping of one direction; returns (absolute phase of the finest, valid)."""
    coarse = analyses[-1]
    # the coarsest phase 2 pi c / p spans [0, 2 pi extent / p): centre the wrap in the unused margin
    margin = math.pi * (1.0 - extent / pitches[-1])
    phase = np.mod(coarse.wrapped_phase.astype(np.float64) + margin, 2 * math.pi) - margin
    valid = coarse.valid.copy()
    for level in range(len(pitches) - 2, -1, -1):
        f = analyses[level]
        predicted = phase * (pitches[level + 1] / pitches[level])
        wrapped = f.wrapped_phase.astype(np.float64)
        order = np.rint((predicted - wrapped) / (2 * math.pi))
        phase = wrapped + 2 * math.pi * order
        valid &= f.valid & (np.abs(phase - predicted) <= max_residual)
    return phase, valid


def projector_coordinates(images, patterns: CalibrationPatterns, *, min_modulation: float = 4.0,
                          saturation_level: float | None = None) -> ProjectorCoordinates:
    """Decode the fringe sets of one pose into projector coordinates per camera pixel.

    Parameters
    ----------
    images : (n_images, H, W) array or sequence, uint8, uint16 or float, DN, in the order of
        :func:`sequence`
    patterns : CalibrationPatterns they were captured with
    min_modulation : DN; a pixel whose ``B`` is lower in any set is invalid
    saturation_level : DN (default by dtype); a pixel clipped in any image is invalid

    A pixel is also invalid where a level's phase disagrees with the coarser level's by more
    than ``pi / 2`` (a fringe order that can't be trusted).
    """
    if not isinstance(patterns, CalibrationPatterns):
        raise CaptureError(f"patterns: expected CalibrationPatterns, got {type(patterns).__name__}")
    try:
        stack = as_image_stack(images, n_images=patterns.n_images)
    except DecodeError as exc:
        raise CaptureError(f"{exc} (the calibration sequence has {patterns.n_images} images: "
                           f"2 directions x {len(patterns.pitches)} pitches x {len(patterns.shifts)} shifts)") from exc
    sat = default_saturation_level(stack.dtype) if saturation_level is None else float(saturation_level)
    n = len(patterns.shifts)
    n_levels = len(patterns.pitches)
    try:
        analyses = [analyze_fringes(stack[k * n:(k + 1) * n], patterns.shifts, min_modulation=min_modulation,
                                    saturation_level=sat) for k in range(2 * n_levels)]
    except DecodeError as exc:
        raise CaptureError(str(exc)) from exc
    vertical, horizontal = analyses[:n_levels], analyses[n_levels:]
    phase_u, valid_u = _absolute_phase(vertical, patterns.pitches, patterns.width, math.pi / 2)
    phase_v, valid_v = _absolute_phase(horizontal, patterns.pitches, patterns.height, math.pi / 2)
    scale = patterns.pitches[0] / (2 * math.pi)
    u = np.where(valid_u, phase_u * scale, np.nan)
    v = np.where(valid_v, phase_v * scale, np.nan)
    texture = np.mean([a.texture for a in analyses], axis=0).astype(np.float32)
    return ProjectorCoordinates(u=u, v=v, texture=texture, modulation_u=vertical[0].modulation,
                                modulation_v=horizontal[0].modulation)


def _local_fit(coord: np.ndarray, weight: np.ndarray, points: np.ndarray, radius: int, min_fraction: float):
    """Weighted quadratic fit of ``coord`` round each point, evaluated at it: (K,) values, NaN where
    fewer than ``min_fraction`` of the window's pixels are valid (or the window leaves the image)."""
    h, w = coord.shape
    out = np.full(len(points), np.nan)
    if len(points) == 0:
        return out
    cx, cy = np.rint(points[:, 0]).astype(np.int64), np.rint(points[:, 1]).astype(np.int64)
    inside = (cx >= radius) & (cx < w - radius) & (cy >= radius) & (cy < h - radius)
    if not inside.any():
        return out
    dy, dx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    rows = cy[inside, None] + dy.ravel()[None, :]
    cols = cx[inside, None] + dx.ravel()[None, :]
    c = coord[rows, cols]
    wt = np.where(np.isfinite(c), weight[rows, cols], 0.0)
    ok = wt > 0
    c = np.where(ok, c, 0.0)
    ex = cols - points[inside, 0:1]
    ey = rows - points[inside, 1:2]
    design = np.stack([np.ones_like(ex), ex, ey, ex * ex, ex * ey, ey * ey], axis=2)  # (K, n, 6)
    dw = design * wt[..., None]
    normal = dw.transpose(0, 2, 1) @ design
    rhs = dw.transpose(0, 2, 1) @ c[..., None]
    enough = ok.mean(axis=1) >= min_fraction
    normal[~enough] = np.eye(6)
    sol = np.linalg.solve(normal, rhs)[..., 0]
    values = np.where(enough, sol[:, 0], np.nan)
    out[np.nonzero(inside)[0]] = values
    return out


def map_to_projector(coordinates: ProjectorCoordinates, camera_points, *, fit_radius: int = 8,
                     min_valid_fraction: float = 0.8) -> np.ndarray:
    """Projector pixels of camera points, from the absolute-phase maps.

    Parameters
    ----------
    coordinates : ProjectorCoordinates of the pose
    camera_points : (K, 2) float, camera pixels (x, y)
    fit_radius : px; ``u`` and ``v`` come from a quadratic fit (weighted by ``B^2``, the inverse
        phase variance) over the ``(2 r + 1)^2`` pixels round each point, evaluated at it
    min_valid_fraction : fraction of that window that must have a valid phase

    Returns
    -------
    (K, 2) float64, projector pixels (u, v); NaN where the phase is invalid under the point
    """
    pts = np.asarray(camera_points, np.float64).reshape(-1, 2)
    if not (isinstance(fit_radius, (int, np.integer)) and 1 <= fit_radius <= 20):
        raise CaptureError(f"fit_radius: expected an integer of 1..20 px, got {fit_radius!r}")
    if not 0 < min_valid_fraction <= 1:
        raise CaptureError(f"min_valid_fraction: expected a fraction in (0, 1], got {min_valid_fraction}")
    u = _local_fit(coordinates.u, coordinates.modulation_u.astype(np.float64) ** 2, pts, int(fit_radius),
                   min_valid_fraction)
    v = _local_fit(coordinates.v, coordinates.modulation_v.astype(np.float64) ** 2, pts, int(fit_radius),
                   min_valid_fraction)
    return np.stack([u, v], axis=1)


class PoseStatus(str, enum.Enum):
    """Whether a pose is used, and if not, why."""

    ok = "ok"  #: the pose is used
    target_not_found = "target not found"  #: no board in the texture image
    too_few_features = "too few features"  #: too few corners found in the camera image
    phase_invalid = "phase invalid under the target"  #: too few corners with a valid phase in both directions
    excluded = "excluded"  #: left out by the user, or as an outlier by the solver


@dataclass(frozen=True)
class PoseMeasurement:
    """The target's corners in one pose, in the camera and in the projector.

    Attributes
    ----------
    name : str, the pose's name (its folder)
    status : PoseStatus
    reason : str, the detail (empty when ok)
    ids : (K,) int32, corner ids with a valid phase (rows of the target's object points)
    object_points : (K, 3) float64, mm, board frame
    camera_points : (K, 2) float64, camera pixels (distorted image)
    projector_points : (K, 2) float64, projector pixels (u, v) (distorted projector image)
    n_detected : int, corners found in the camera image (before the phase test)
    image_size : (width, height) of the camera images
    coordinates : ProjectorCoordinates of the pose (texture and phase maps), kept for the solver's
        refinement of the corners; None when the pose isn't usable
    fit_radius, min_valid_fraction : the settings of :func:`map_to_projector` used
    """

    name: str
    status: PoseStatus
    reason: str
    ids: np.ndarray
    object_points: np.ndarray
    camera_points: np.ndarray
    projector_points: np.ndarray
    n_detected: int
    image_size: tuple[int, int]
    coordinates: ProjectorCoordinates | None = None
    fit_radius: int = 8
    min_valid_fraction: float = 0.8

    @property
    def ok(self) -> bool:
        return self.status is PoseStatus.ok


@dataclass(frozen=True)
class PoseCapture:
    """The camera images of one target pose.

    Attributes
    ----------
    name : str
    images : (n_images, H, W) uint8 or uint16, DN, in the order of :func:`sequence`
    """

    name: str
    images: np.ndarray

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and self.name):
            raise CaptureError(f"name: expected a non-empty pose name, got {self.name!r}")
        images = np.asarray(self.images)
        if images.ndim != 3:
            raise CaptureError(f"images: expected (n_images, H, W) camera images of pose {self.name}, "
                               f"got shape {images.shape}")
        object.__setattr__(self, "images", images)


def measure_pose(capture: PoseCapture, target: ChArUcoTarget, patterns: CalibrationPatterns, *,
                 min_features: int = 12, min_modulation: float = 4.0, fit_radius: int = 8,
                 min_valid_fraction: float = 0.8) -> PoseMeasurement:
    """Find the corners of one pose and their projector coordinates.

    Parameters
    ----------
    capture : PoseCapture
    target : ChArUcoTarget on the images
    patterns : CalibrationPatterns the images were captured with
    min_features : corners (with a valid phase) a pose needs to be used
    min_modulation : DN, see :func:`projector_coordinates`
    fit_radius, min_valid_fraction : see :func:`map_to_projector`

    Returns
    -------
    PoseMeasurement; a pose that can't be used has ``status`` saying why and no points.
    """
    if not isinstance(capture, PoseCapture):
        raise CaptureError(f"capture: expected a PoseCapture, got {type(capture).__name__}")
    if not (isinstance(min_features, int) and min_features >= 4):
        raise CaptureError(f"min_features: expected an integer >= 4, got {min_features!r}")
    coords = projector_coordinates(capture.images, patterns, min_modulation=min_modulation)
    h, w = coords.u.shape
    detection = detect_target(coords.texture, target)
    empty = dict(ids=np.zeros(0, np.int32), object_points=np.zeros((0, 3)), camera_points=np.zeros((0, 2)),
                 projector_points=np.zeros((0, 2)), image_size=(w, h))
    if not detection.found:
        return PoseMeasurement(capture.name, PoseStatus.target_not_found, detection.reason, n_detected=0, **empty)
    n_detected = len(detection.ids)
    if n_detected < min_features:
        return PoseMeasurement(capture.name, PoseStatus.too_few_features,
                               f"{n_detected} corners found, {min_features} needed", n_detected=n_detected, **empty)
    pts = detection.image_points
    uv = map_to_projector(coords, pts, fit_radius=fit_radius, min_valid_fraction=min_valid_fraction)
    good = np.isfinite(uv).all(axis=1)
    if good.sum() < min_features:
        return PoseMeasurement(capture.name, PoseStatus.phase_invalid,
                               f"{n_detected} corners found, {int(good.sum())} with a valid phase in both "
                               f"directions, {min_features} needed", n_detected=n_detected, **empty)
    ids = detection.ids[good]
    return PoseMeasurement(capture.name, PoseStatus.ok, "", ids=ids, object_points=target.object_points()[ids],
                           camera_points=pts[good], projector_points=uv[good], n_detected=n_detected,
                           image_size=(w, h), coordinates=coords, fit_radius=fit_radius,
                           min_valid_fraction=min_valid_fraction)


def save_captures(captures: list[PoseCapture], folder: str | Path) -> None:
    """Write captures as ``folder/<name>/00.png, 01.png, ...`` (the layout :func:`load_captures` reads)."""
    folder = Path(folder)
    for c in captures:
        d = folder / c.name
        d.mkdir(parents=True, exist_ok=True)
        for k, image in enumerate(c.images):
            if not cv2.imwrite(str(d / f"{k:02d}.png"), image):
                raise CaptureError(f"folder {d}: could not write {k:02d}.png")


def load_captures(folder: str | Path, patterns: CalibrationPatterns) -> list[PoseCapture]:
    """Read one sub-folder per pose (sorted by name), each with the images of :func:`sequence`.

    Raises
    ------
    CaptureError
        No such folder, no pose sub-folder, a pose with the wrong number of images, unreadable
        or colour images, or images of different sizes.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CaptureError(f"captures {folder}: no such folder")
    poses = sorted(p for p in folder.iterdir() if p.is_dir())
    if not poses:
        raise CaptureError(f"captures {folder}: expected one sub-folder of images per target pose, found none")
    n = patterns.n_images
    out = []
    for d in poses:
        files = image_files(d)
        if len(files) != n:
            raise CaptureError(f"captures {d}: expected {n} images (2 directions x {len(patterns.pitches)} pitches x "
                               f"{len(patterns.shifts)} shifts), got {len(files)}")
        images = read_gray_stack(files, CaptureError)
        if out and images.shape != out[0].images.shape:
            h, w = out[0].images.shape[1:]
            raise CaptureError(f"image {files[0]}: expected {w}x{h} like the first image, "
                               f"got {images.shape[2]}x{images.shape[1]}")
        out.append(PoseCapture(d.name, images))
    return out


#: file names read as camera images
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".pgm")


def image_files(folder: Path) -> list[Path]:
    """The image files of ``folder`` (by :data:`IMAGE_SUFFIXES`), sorted by name."""
    return sorted(f for f in Path(folder).iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
