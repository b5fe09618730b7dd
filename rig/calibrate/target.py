"""The planar calibration target: a ChArUco board, and finding its corners in the texture image.

A ChArUco board is a chessboard whose white squares hold ArUco markers. The
corners of the chessboard are the features: found by the saddle point of the
intensity (:func:`cv2.cornerSubPix`), they are as precise as a plain
chessboard's, and the markers name each corner, so a board seen only in part
(cut by the camera's or the projector's frame, or by a shadow) still gives
correctly numbered features. A circle grid would need the whole grid in view,
and the centre of a circle's image is biased by perspective.

The board frame (mm): origin at the outer corner of the first (top-left)
square of the printed image, ``x`` along the rows of squares, ``y`` down the
columns, ``z = 0`` on the surface and ``+z`` into the board (OpenCV's board
convention), so a board facing the camera has ``z`` along the camera's line
of sight. Corner ``k`` (the ChArUco id) is at
``((k % (squares_x - 1) + 1) * square_mm, (k // (squares_x - 1) + 1) * square_mm, 0)``.

A target is described by a JSON or YAML file whose keys are the fields of
:class:`ChArUcoTarget` (all optional), for example::

    {"squares_x": 13, "squares_y": 9, "square_mm": 18.0, "marker_mm": 10.8, "dictionary": "DICT_4X4_100"}
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, NamedTuple

import cv2
import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from rig.calibration import CalibrationError

__all__ = [
    "TargetError",
    "ChArUcoTarget",
    "TargetDetection",
    "load_target",
    "detect_target",
]


class TargetError(CalibrationError):
    """A target description or a target image that can't be used."""


class ChArUcoTarget(BaseModel):
    """A printed ChArUco board (OpenCV's ``cv2.aruco.CharucoBoard``), sizes in mm."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    squares_x: Annotated[int, Field(ge=3, le=64, description="squares along the board's x axis (columns)")] = 13
    squares_y: Annotated[int, Field(ge=3, le=64, description="squares along the board's y axis (rows)")] = 9
    square_mm: Annotated[float, Field(gt=0.0, description="edge of a chessboard square, mm (as printed)")] = 18.0
    marker_mm: Annotated[float, Field(gt=0.0, description=(
        "edge of an ArUco marker, mm (< square_mm); a margin of a fifth of the square round it keeps "
        "the corner refinement's window clear of the marker's edges"))] = 10.8
    dictionary: str = Field("DICT_4X4_100", description="OpenCV predefined ArUco dictionary name")

    @model_validator(mode="after")
    def _check(self) -> "ChArUcoTarget":
        if not self.marker_mm < self.square_mm:
            raise ValueError(f"marker_mm: expected less than square_mm = {self.square_mm}, got {self.marker_mm}")
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"dictionary: expected an OpenCV predefined dictionary such as DICT_4X4_100, "
                             f"got {self.dictionary!r}")
        n_markers = (self.squares_x * self.squares_y) // 2
        size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)).bytesList.shape[0]
        if n_markers > size:
            raise ValueError(f"dictionary: {self.dictionary} holds {size} markers, the board needs {n_markers}")
        return self

    @property
    def n_corners(self) -> int:
        """Number of inner chessboard corners (the features)."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the squares' area, mm."""
        return (self.squares_x * self.square_mm, self.squares_y * self.square_mm)

    def board(self) -> cv2.aruco.CharucoBoard:
        """A new OpenCV board object for this target."""
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), float(self.square_mm),
                                      float(self.marker_mm), dictionary)

    def object_points(self) -> np.ndarray:
        """(n_corners, 3) float64, mm, board frame: the corners in ChArUco id order."""
        k = np.arange(self.n_corners)
        nx = self.squares_x - 1
        return np.stack([(k % nx + 1) * self.square_mm, (k // nx + 1) * self.square_mm,
                         np.zeros(len(k))], axis=1).astype(np.float64)

    def print_image(self, px_per_mm: float = 10.0) -> np.ndarray:
        """(H, W) float64 in [0, 1]: the printed board (0 black, 1 white) at ``px_per_mm``.

        Pixel ``(col, row)`` covers board ``x`` in ``[col, col + 1] / px_per_mm`` (centre at
        ``(col + 0.5) / px_per_mm``), and likewise for ``y``.
        """
        if not (px_per_mm > 0 and math.isfinite(px_per_mm)):
            raise TargetError(f"px_per_mm: expected a positive resolution, got {px_per_mm}")
        w, h = self.size_mm
        size = (int(round(w * px_per_mm)), int(round(h * px_per_mm)))
        if not np.allclose(np.array(size) / px_per_mm, (w, h), atol=1e-6):
            raise TargetError(f"px_per_mm: {px_per_mm} doesn't make a whole number of pixels of the "
                              f"{w} x {h} mm board")
        image = self.board().generateImage(size, marginSize=0, borderBits=1)
        return image.astype(np.float64) / 255.0


def read_model(model: type[BaseModel], path: str | Path | None, what: str, error: type[Exception]):
    """Validate a JSON or YAML file of ``model``'s fields (``None``: the defaults); ``error`` names the problems."""
    if path is None:
        return model()
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} {path}: no such file")
    text = path.read_text()
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise error(f"{what} {path}: not valid JSON/YAML ({exc})") from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise error(f"{what} {path}: expected a mapping of fields, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            (f"{'.'.join(map(str, e['loc']))}: " if e["loc"] else "") + e["msg"].removeprefix("Value error, ")
            for e in exc.errors())
        raise error(f"{what} {path}: {problems}") from exc


def load_target(path: str | Path | None) -> ChArUcoTarget:
    """Read a target description (JSON or YAML); ``None`` gives the default board."""
    return read_model(ChArUcoTarget, path, "target description", TargetError)


class TargetDetection(NamedTuple):
    """The target's corners found in one image.

    Attributes
    ----------
    ids : (K,) int32, ChArUco corner ids (rows of :meth:`ChArUcoTarget.object_points`), ascending
    image_points : (K, 2) float64, camera pixels (x, y), distorted image, sub-pixel
    n_markers : int, ArUco markers decoded
    reason : str, empty when corners were found, otherwise why none were
    """

    ids: np.ndarray
    image_points: np.ndarray
    n_markers: int
    reason: str

    @property
    def found(self) -> bool:
        return len(self.ids) > 0


def _to_uint8(texture: np.ndarray) -> np.ndarray:
    """Stretch the texture's 0.5 .. 99.5 percentiles to 0 .. 255."""
    lo, hi = np.percentile(texture, [0.5, 99.5])
    if not hi > lo:
        return np.zeros(texture.shape, np.uint8)
    return np.clip(np.rint((texture - lo) * (255.0 / (hi - lo))), 0, 255).astype(np.uint8)


def detect_target(texture, target: ChArUcoTarget, *, refine_window: int | None = None) -> TargetDetection:
    """Find the ChArUco corners in a fringe-free image of the board.

    Parameters
    ----------
    texture : (H, W) array (uint8, uint16 or float), DN: the texture image (``A + B`` of the fringes)
    target : ChArUcoTarget
    refine_window : half size (px) of the :func:`cv2.cornerSubPix` window; default 70 % of the
        white gap between a corner and the nearest marker edge as seen (the nearest corner
        distance times ``(square_mm - marker_mm) / (2 square_mm)``), between 2 and 10 px: a
        window that reaches a marker's edge pulls the corner off

    Returns
    -------
    TargetDetection (no corners, with the reason, when the board isn't found)

    Raises
    ------
    TargetError
        ``texture`` is not a 2-D finite image, or ``target`` not a ChArUcoTarget.
    """
    if not isinstance(target, ChArUcoTarget):
        raise TargetError(f"target: expected a ChArUcoTarget, got {type(target).__name__}")
    image = np.asarray(texture)
    if image.ndim != 2 or min(image.shape) < 16:
        raise TargetError(f"texture: expected a 2-D grayscale image of at least 16x16 pixels, got shape {image.shape}")
    if image.dtype.kind not in "uif":
        raise TargetError(f"texture: expected a numeric image, got dtype {image.dtype}")
    image = image.astype(np.float32)
    if not np.isfinite(image).all():
        raise TargetError("texture: expected finite values, got NaN or infinity")
    gray = _to_uint8(image)
    none = TargetDetection(np.zeros(0, np.int32), np.zeros((0, 2)), 0, "")
    if not gray.any():
        return none._replace(reason="target not found: the texture image is uniform (no light?)")
    detector = cv2.aruco.CharucoDetector(target.board())
    params = cv2.aruco.DetectorParameters()
    # read each marker bit from more pixels, away from the blurred cell edges: decodes the small
    # markers of a board seen whole (about 4 px per bit) far more often than OpenCV's defaults
    params.perspectiveRemovePixelPerCell = 8
    params.perspectiveRemoveIgnoredMarginPerCell = 0.25
    detector.setDetectorParameters(params)
    corners, ids, _, marker_ids = detector.detectBoard(gray)
    n_markers = 0 if marker_ids is None else len(marker_ids)
    if ids is None or len(ids) == 0:
        why = "no ArUco marker decoded" if n_markers == 0 else f"{n_markers} markers decoded but no corner between them"
        return none._replace(n_markers=n_markers, reason=f"target not found: {why}")
    ids = ids.ravel().astype(np.int32)
    pts = corners.reshape(-1, 2).astype(np.float32)
    if refine_window is None:
        d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts)) * 1e9
        nearest = float(d.min()) if len(pts) > 1 else 40.0
        gap = (target.square_mm - target.marker_mm) / (2 * target.square_mm)
        refine_window = int(np.clip(round(0.7 * gap * nearest), 2, 10))
    if not (isinstance(refine_window, (int, np.integer)) and 1 <= refine_window <= 30):
        raise TargetError(f"refine_window: expected an integer half size of 1..30 px, got {refine_window}")
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    pts = cv2.cornerSubPix(image, pts.reshape(-1, 1, 2), (int(refine_window), int(refine_window)), (-1, -1),
                           crit).reshape(-1, 2)
    order = np.argsort(ids)
    return TargetDetection(ids[order], pts[order].astype(np.float64), n_markers, "")
