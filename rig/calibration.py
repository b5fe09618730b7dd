"""Calibration of a camera-projector rig.

The file format is fixed by shared/DESIGN.md: OpenCV FileStorage YAML with
``camera_matrix`` (3x3), ``camera_distortion`` (1x5, k1 k2 p1 p2 k3),
``camera_size`` ([width, height]), ``projector_matrix``,
``projector_distortion``, ``projector_size``, ``R`` (3x3) and ``T`` (3x1, mm),
the pose of the projector in the camera frame::

    X_projector = R @ X_camera + T

Units are millimetres; the camera frame is OpenCV's (x right, y down, z
forward). The projector is modelled as an inverse camera with the same
pinhole-plus-distortion model.

Optional keys written by other parts of facetrack are carried through:
``world_to_camera`` (4x4, the rigid transform from an imported world frame);
``phase_lut`` (1xN, rad: the phase-error look-up table of rig.decode.lut, the
mean error per bin of the measured wrapped phase), ``phase_lut_shifts`` (1xK,
rad: the phase shifts it was built for; required with ``phase_lut``) and
``projector_gamma`` (a real: the projector's response exponent, for the
texture). Files without them load with None.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

__all__ = [
    "Calibration",
    "CalibrationError",
    "load_calibration",
    "save_calibration",
    "from_projection_matrices",
    "look_at",
    "project",
    "distort",
]


class CalibrationError(ValueError):
    """A calibration file or calibration data that can't be used."""


def _as_matrix(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{name}: expected a numeric array of shape {shape}, got {value!r}") from exc
    if arr.size != math.prod(shape):
        raise CalibrationError(f"{name}: expected shape {shape}, got shape {arr.shape}")
    arr = arr.reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{name}: expected finite values, got {arr.tolist()}")
    return arr


def _as_size(name: str, value) -> tuple[int, int]:
    arr = np.asarray(value).ravel()
    if arr.size != 2 or not np.all(np.isfinite(arr.astype(float))):
        raise CalibrationError(f"{name}: expected [width, height], got {np.asarray(value).tolist()}")
    w, h = (int(round(float(x))) for x in arr)
    if w <= 0 or h <= 0 or not np.allclose(arr.astype(float), [w, h]):
        raise CalibrationError(f"{name}: expected two positive integers [width, height], got {arr.tolist()}")
    return (w, h)


def _check_intrinsics(name: str, k: np.ndarray) -> None:
    if k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
        raise CalibrationError(
            f"{name}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {k.tolist()}"
        )


def _check_phase_lut(c, set_) -> None:
    if (c.phase_lut is None) != (c.phase_lut_shifts is None):
        raise CalibrationError("phase_lut, phase_lut_shifts: expected both or neither, got "
                               f"{'phase_lut' if c.phase_lut is not None else 'phase_lut_shifts'} alone")
    if c.phase_lut is not None:
        for name, low in (("phase_lut", 8), ("phase_lut_shifts", 3)):
            try:
                arr = np.asarray(getattr(c, name), dtype=np.float64).ravel().copy()
            except (TypeError, ValueError) as exc:
                raise CalibrationError(f"{name}: expected a 1xN matrix of numbers, got {getattr(c, name)!r}") from exc
            if arr.size < low or not np.all(np.isfinite(arr)):
                raise CalibrationError(f"{name}: expected at least {low} finite values (rad), got {arr.size} values"
                                       f"{'' if np.all(np.isfinite(arr)) else ' with NaN or infinity'}")
            arr.setflags(write=False)
            set_(name, arr)
        worst = float(np.max(np.abs(c.phase_lut)))
        if worst > 1.0:
            raise CalibrationError(f"phase_lut: expected phase errors within +-1 rad, got up to {worst:.3g} rad")
    if c.projector_gamma is not None:
        try:
            gamma = float(c.projector_gamma)
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"projector_gamma: expected a positive number, got {c.projector_gamma!r}") from exc
        if not (0.1 < gamma <= 10.0):
            raise CalibrationError(f"projector_gamma: expected a value in (0.1, 10], got {gamma}")
        set_("projector_gamma", gamma)


def _check_rotation(r: np.ndarray) -> None:
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise CalibrationError(f"R: expected a rotation matrix (orthonormal, det +1), got {r.tolist()}")


@dataclass(frozen=True)
class Calibration:
    """Intrinsics of the camera and projector and their relative pose.

    Attributes
    ----------
    camera_matrix, projector_matrix : (3, 3) float64, pixels
    camera_distortion, projector_distortion : (5,) float64, OpenCV order k1 k2 p1 p2 k3
    camera_size, projector_size : (width, height) in pixels
    R : (3, 3) float64, rotation camera -> projector
    T : (3,) float64, mm, so that ``X_projector = R @ X_camera + T``
    world_to_camera : (4, 4) float64 or None, optional rigid transform of an
        imported world frame into the camera frame (mm).
    phase_lut : (N,) float64 or None, rad, phase-error table (N >= 8, entries within +-1 rad)
    phase_lut_shifts : (K,) float64 or None, rad, the shifts of ``phase_lut`` (given with it)
    projector_gamma : float or None, the projector's response ``E = level ** gamma``
    """

    camera_matrix: np.ndarray
    camera_distortion: np.ndarray
    camera_size: tuple[int, int]
    projector_matrix: np.ndarray
    projector_distortion: np.ndarray
    projector_size: tuple[int, int]
    R: np.ndarray
    T: np.ndarray
    world_to_camera: np.ndarray | None = field(default=None)
    phase_lut: np.ndarray | None = field(default=None)
    phase_lut_shifts: np.ndarray | None = field(default=None)
    projector_gamma: float | None = field(default=None)

    def __post_init__(self) -> None:
        def set_(name, value):
            object.__setattr__(self, name, value)

        set_("camera_matrix", _as_matrix("camera_matrix", self.camera_matrix, (3, 3)))
        set_("projector_matrix", _as_matrix("projector_matrix", self.projector_matrix, (3, 3)))
        set_("camera_distortion", _as_matrix("camera_distortion", self.camera_distortion, (5,)))
        set_("projector_distortion", _as_matrix("projector_distortion", self.projector_distortion, (5,)))
        set_("camera_size", _as_size("camera_size", self.camera_size))
        set_("projector_size", _as_size("projector_size", self.projector_size))
        set_("R", _as_matrix("R", self.R, (3, 3)))
        set_("T", _as_matrix("T", self.T, (3,)))
        if self.world_to_camera is not None:
            set_("world_to_camera", _as_matrix("world_to_camera", self.world_to_camera, (4, 4)))
        _check_phase_lut(self, set_)
        _check_intrinsics("camera_matrix", self.camera_matrix)
        _check_intrinsics("projector_matrix", self.projector_matrix)
        _check_rotation(self.R)
        for arr in (self.camera_matrix, self.projector_matrix, self.camera_distortion,
                    self.projector_distortion, self.R, self.T):
            arr.setflags(write=False)

    @property
    def projector_projection(self) -> np.ndarray:
        """(3, 4) float64: ``projector_matrix @ [R | T]``, camera frame -> projector pixels (undistorted)."""
        return self.projector_matrix @ np.hstack([self.R, self.T[:, None]])

    @property
    def projector_center(self) -> np.ndarray:
        """(3,) float64, mm: the projector's centre of projection in the camera frame."""
        return -self.R.T @ self.T

    def replace(self, **changes) -> "Calibration":
        return replace(self, **changes)

    def check_image_size(self, shape: tuple[int, ...], name: str = "images") -> None:
        """Raise when an image of ``shape`` (H, W) doesn't come from this calibration's camera."""
        w, h = self.camera_size
        if tuple(shape[:2]) != (h, w):
            raise CalibrationError(
                f"{name}: the calibration is for a {w}x{h} camera, got images of {shape[1]}x{shape[0]}"
            )

    def project_to_camera(self, xyz: np.ndarray) -> np.ndarray:
        """Project (N, 3) camera-frame points (mm) to (N, 2) distorted camera pixels."""
        return project(xyz, self.camera_matrix, self.camera_distortion)

    def project_to_projector(self, xyz: np.ndarray) -> np.ndarray:
        """Project (N, 3) camera-frame points (mm) to (N, 2) distorted projector pixels."""
        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        return project(xyz @ self.R.T + self.T, self.projector_matrix, self.projector_distortion)


def distort(xy: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    """Apply OpenCV's lens model (k1 k2 p1 p2 k3) to (N, 2) normalized image coordinates."""
    k1, k2, p1, p2, k3 = distortion
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def project(xyz: np.ndarray, matrix: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    """Pinhole projection with OpenCV's distortion and the full 3x3 matrix (skew included).

    ``xyz`` (N, 3) mm in the device frame -> (N, 2) pixels; NaN for points at
    or behind the centre of projection.
    """
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    z = xyz[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = xyz[:, :2] / np.where(z > 0, z, np.nan)[:, None]
    xy = distort(xy, distortion)
    return xy @ matrix[:2, :2].T + matrix[:2, 2]


_REQUIRED = ("camera_matrix", "camera_distortion", "camera_size", "projector_matrix",
             "projector_distortion", "projector_size", "R", "T")
_OPTIONAL = ("world_to_camera", "phase_lut", "phase_lut_shifts", "projector_gamma")


def _read_node(fs: cv2.FileStorage, key: str):
    node = fs.getNode(key)
    if node.empty() or node.isNone():
        return None
    if node.isSeq():
        return [node.at(i).real() for i in range(node.size())]
    if node.isReal() or node.isInt():
        return node.real()
    try:
        mat = node.mat()
    except cv2.error as exc:  # a string or a mapping where a matrix belongs
        raise CalibrationError(f"{key}: expected a matrix or a sequence of numbers") from exc
    if mat is None:
        raise CalibrationError(f"{key}: expected a matrix or a sequence of numbers")
    return mat


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration file (OpenCV FileStorage YAML, keys of shared/DESIGN.md)."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"calibration file {path}: no such file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # OpenCV's parser raises SystemError on some malformed YAML
        raise CalibrationError(f"calibration file {path}: not an OpenCV FileStorage file ({exc})") from exc
    if not fs.isOpened():
        raise CalibrationError(f"calibration file {path}: could not be opened as OpenCV FileStorage")
    try:
        values = {key: _read_node(fs, key) for key in _REQUIRED + _OPTIONAL}
    except CalibrationError as exc:
        raise CalibrationError(f"calibration file {path}: {exc}") from exc
    finally:
        fs.release()
    missing = [k for k in _REQUIRED if values[k] is None]
    if missing:
        raise CalibrationError(f"calibration file {path}: missing keys {', '.join(missing)}")
    try:
        return Calibration(**values)
    except CalibrationError as exc:
        raise CalibrationError(f"calibration file {path}: {exc}") from exc


def save_calibration(calibration: Calibration, path: str | Path,
                     extra: Callable[[cv2.FileStorage], None] | None = None) -> None:
    """Write ``calibration`` as OpenCV FileStorage YAML (shared/DESIGN.md).

    ``extra(fs)``, when given, writes more keys into the same document (a calibration report, say)
    after the calibration's own; :func:`load_calibration` ignores keys it doesn't know.
    """
    path = Path(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise CalibrationError(f"calibration file {path}: can't be written")
    try:
        c = calibration
        fs.write("camera_matrix", c.camera_matrix)
        fs.write("camera_distortion", c.camera_distortion.reshape(1, 5))
        fs.write("camera_size", np.array([c.camera_size], dtype=np.int32))
        fs.write("projector_matrix", c.projector_matrix)
        fs.write("projector_distortion", c.projector_distortion.reshape(1, 5))
        fs.write("projector_size", np.array([c.projector_size], dtype=np.int32))
        fs.write("R", c.R)
        fs.write("T", c.T.reshape(3, 1))
        if c.world_to_camera is not None:
            fs.write("world_to_camera", c.world_to_camera)
        if c.phase_lut is not None:
            fs.write("phase_lut", c.phase_lut.reshape(1, -1))
            fs.write("phase_lut_shifts", c.phase_lut_shifts.reshape(1, -1))
        if c.projector_gamma is not None:
            fs.write("projector_gamma", float(c.projector_gamma))
        if extra is not None:
            extra(fs)
    finally:
        fs.release()


def _decompose(name: str, p) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = _as_matrix(name, p, (3, 4))
    if abs(np.linalg.det(p[:, :3])) < 1e-12:
        raise CalibrationError(f"{name}: the left 3x3 block is singular, not a projection matrix")
    k, r, c_h = cv2.decomposeProjectionMatrix(p)[:3]
    # Make the intrinsics positive-diagonal with K[2, 2] = 1.
    signs = np.diag(np.sign(np.diag(k)))
    k, r = k @ signs, signs @ r
    if np.linalg.det(r) < 0:
        raise CalibrationError(f"{name}: the projection matrix has a reflection (det < 0), scale it by -1")
    k = k / k[2, 2]
    centre = (c_h[:3] / c_h[3]).ravel()
    t = -r @ centre
    return k, r, t


def from_projection_matrices(camera_projection, projector_projection,
                             camera_size: tuple[int, int], projector_size: tuple[int, int]) -> Calibration:
    """Build a calibration from two 3x4 projection matrices of a common world frame.

    Lens distortion is zero (the images are assumed rectified). The camera
    frame becomes the reference, and ``world_to_camera`` keeps the world frame.
    """
    kc, rc, tc = _decompose("camera_projection", camera_projection)
    kp, rp, tp = _decompose("projector_projection", projector_projection)
    r = rp @ rc.T
    t = tp - r @ tc
    world_to_camera = np.eye(4)
    world_to_camera[:3, :3], world_to_camera[:3, 3] = rc, tc
    return Calibration(
        camera_matrix=kc, camera_distortion=np.zeros(5), camera_size=camera_size,
        projector_matrix=kp, projector_distortion=np.zeros(5), projector_size=projector_size,
        R=r, T=t, world_to_camera=world_to_camera,
    )


def look_at(eye, target, up=(0.0, -1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Pose of a device at ``eye`` looking at ``target`` (camera-frame points, mm).

    Returns ``(R, T)`` with ``X_device = R @ X_camera + T`` and the device's
    axes in OpenCV's convention (z along the line of sight, y towards ``-up``).
    """
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(-up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    return r, -r @ eye
