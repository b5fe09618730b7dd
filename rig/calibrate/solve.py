"""Camera, projector and stereo calibration from the measured poses, and the report.

Zhang & Huang (2006): once every target corner has a camera pixel and a
projector pixel, the projector is calibrated exactly like a camera
(:func:`cv2.calibrateCamera`, Zhang's planar method); then
:func:`cv2.stereoCalibrate` gives the devices' relative pose ``R, T`` with
``X_projector = R @ X_camera + T`` (mm), the convention of the calibration
file (shared/DESIGN.md). By default the stereo step also refines both
devices' intrinsics, starting from their own calibrations, with the board
poses shared by both (``refine_intrinsics=False`` keeps them fixed): the
camera's well-seen board poses steady the projector's narrow view.

The corners are then refined in a fronto-parallel view of each pose
(:mod:`rig.calibrate.refine`, Datta, Kim & Kanade 2009), their projector
pixels read again from the phase at the refined positions, and everything
calibrated again (``refine_corners`` rounds, 2 by default).

Both devices get OpenCV's lens model k1 k2 p1 p2 (k3 fixed at 0 by default: it
is poorly determined by a dozen poses of a board that doesn't reach the image
corners).

The calibration file holds the keys of shared/DESIGN.md, which
:func:`rig.calibration.load_calibration` reads, and these extra keys:
``camera_rms_px``, ``projector_rms_px`` (each device's own calibration),
``stereo_rms_px`` (both devices, the board poses shared), and ``poses``, a
sequence of maps ``name, status, reason, n_features, camera_rms_px,
projector_rms_px`` (the per-pose table; the errors are those of the stereo
model, -1 for a pose that wasn't used), so a bad pose can be spotted and left
out (``exclude``).

References
----------
Z. Zhang, *A flexible new technique for camera calibration*, IEEE PAMI 22(11), 2000.
S. Zhang, P. S. Huang, *Novel method for structured light system calibration*,
Optical Engineering 45(8), 083601, 2006.
A. Datta, J.-S. Kim, T. Kanade, *Accurate camera calibration using iterative
refinement of control points*, ICCV Workshops 2009.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from rig.calibrate.capture import (CalibrationPatterns, PoseCapture, PoseMeasurement, PoseStatus, map_to_projector,
                                   measure_pose)
from rig.calibrate.refine import fronto_parallel_corners
from rig.calibrate.target import ChArUcoTarget
from rig.calibration import Calibration, CalibrationError, save_calibration

__all__ = ["PoseReport", "CalibrationResult", "calibrate", "calibrate_captures", "save_result", "MIN_POSES"]

#: Poses with usable features that a calibration needs at least.
MIN_POSES = 3


@dataclass(frozen=True)
class PoseReport:
    """One pose in the calibration report.

    Attributes
    ----------
    name : str
    status : PoseStatus (``ok`` when the pose was used)
    reason : str, the detail when it wasn't
    n_features : int, corners used (0 when the pose wasn't used)
    camera_rms_px, projector_rms_px : float, RMS reprojection error of the pose's corners in the
        stereo model, pixels; NaN when the pose wasn't used
    """

    name: str
    status: PoseStatus
    reason: str
    n_features: int
    camera_rms_px: float
    projector_rms_px: float

    def as_dict(self) -> dict:
        return {"name": self.name, "status": self.status.value, "reason": self.reason,
                "n_features": self.n_features,
                "camera_rms_px": None if math.isnan(self.camera_rms_px) else self.camera_rms_px,
                "projector_rms_px": None if math.isnan(self.projector_rms_px) else self.projector_rms_px}


@dataclass(frozen=True)
class CalibrationResult:
    """A calibration and how well it fits.

    Attributes
    ----------
    calibration : Calibration
    camera_rms_px : float, RMS reprojection error of the camera's own calibration, pixels
    projector_rms_px : float, the same for the projector, projector pixels
    stereo_rms_px : float, RMS over both devices in the stereo model (board poses shared)
    poses : tuple of PoseReport, in input order
    board_to_camera : (P_used, 4, 4) float64, the estimated board poses of the used poses, mm
    """

    calibration: Calibration
    camera_rms_px: float
    projector_rms_px: float
    stereo_rms_px: float
    poses: tuple[PoseReport, ...]
    board_to_camera: np.ndarray

    @property
    def n_poses_used(self) -> int:
        return sum(p.status is PoseStatus.ok for p in self.poses)

    def as_dict(self) -> dict:
        """The report as plain JSON-able data."""
        c = self.calibration
        return {
            "camera_rms_px": self.camera_rms_px, "projector_rms_px": self.projector_rms_px,
            "stereo_rms_px": self.stereo_rms_px, "n_poses_used": self.n_poses_used,
            "camera_matrix": c.camera_matrix.tolist(), "camera_distortion": c.camera_distortion.tolist(),
            "camera_size": list(c.camera_size), "projector_matrix": c.projector_matrix.tolist(),
            "projector_distortion": c.projector_distortion.tolist(), "projector_size": list(c.projector_size),
            "R": c.R.tolist(), "T": c.T.tolist(),
            "poses": [p.as_dict() for p in self.poses],
        }


def _check_size(name: str, size) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in size)
    except (TypeError, ValueError):
        raise CalibrationError(f"{name}: expected (width, height) in pixels, got {size!r}") from None
    if w <= 0 or h <= 0:
        raise CalibrationError(f"{name}: expected positive (width, height), got {size!r}")
    return (w, h)


def _rms(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))) if len(err) else math.nan


class _Solution(NamedTuple):
    calibration: Calibration
    camera_rms_px: float
    projector_rms_px: float
    stereo_rms_px: float
    board_to_camera: np.ndarray


def _solve(corner_sets, camera_size, projector_size, flags: int, refine_intrinsics: bool) -> _Solution:
    """calibrateCamera for each device, then stereoCalibrate; corner_sets: (object, camera, projector) per pose."""
    obj = [o.astype(np.float32) for o, _, _ in corner_sets]
    cam = [c.astype(np.float32).reshape(-1, 1, 2) for _, c, _ in corner_sets]
    prj = [p.astype(np.float32).reshape(-1, 1, 2) for _, _, p in corner_sets]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    stereo_flags = (cv2.CALIB_USE_INTRINSIC_GUESS | flags) if refine_intrinsics else cv2.CALIB_FIX_INTRINSIC
    try:
        cam_rms, kc, dc, _, _ = cv2.calibrateCamera(obj, cam, camera_size, None, None, flags=flags, criteria=crit)
        prj_rms, kp, dp, _, _ = cv2.calibrateCamera(obj, prj, projector_size, None, None, flags=flags,
                                                    criteria=crit)
        out = cv2.stereoCalibrateExtended(obj, cam, prj, kc, dc, kp, dp, camera_size, None, None,
                                          flags=stereo_flags, criteria=crit)
    except cv2.error as exc:
        raise CalibrationError(f"measurements: OpenCV could not calibrate from {len(obj)} poses ({exc.err})") from exc
    stereo_rms, r, t, rvecs, tvecs = out[0], out[5], out[6], out[9], out[10]
    if refine_intrinsics:
        kc, dc, kp, dp = out[1], out[2], out[3], out[4]
    calibration = Calibration(camera_matrix=kc, camera_distortion=np.ravel(dc)[:5], camera_size=camera_size,
                              projector_matrix=kp, projector_distortion=np.ravel(dp)[:5],
                              projector_size=projector_size, R=r, T=np.ravel(t))
    poses = np.empty((len(obj), 4, 4))
    for i in range(len(obj)):
        poses[i] = np.eye(4)
        poses[i, :3, :3] = cv2.Rodrigues(np.asarray(rvecs[i], np.float64))[0]
        poses[i, :3, 3] = np.ravel(tvecs[i])
    return _Solution(calibration, float(cam_rms), float(prj_rms), float(stereo_rms), poses)


def calibrate(measurements, camera_size, projector_size, target: ChArUcoTarget | None = None, *, exclude=(),
              fix_k3: bool = True, refine_intrinsics: bool = True, refine_corners: int = 2) -> CalibrationResult:
    """Calibrate the camera, the projector and their pose from measured target poses.

    Parameters
    ----------
    measurements : sequence of PoseMeasurement (from :func:`rig.calibrate.capture.measure_pose`)
    camera_size, projector_size : (width, height), pixels
    exclude : names of poses to leave out (reported as ``excluded``)
    target : ChArUcoTarget of the measurements; needed by ``refine_corners`` (default: the default board)
    fix_k3 : keep the sixth-order radial term k3 at 0 for both devices
    refine_intrinsics : let the stereo step refine both devices' intrinsics with the board poses
        shared (otherwise they stay those of each device's own calibration)
    refine_corners : rounds of corner refinement in the fronto-parallel view
        (:func:`fronto_parallel_corners`), each followed by a new calibration; 0 keeps the corners
        found in the camera image

    Returns
    -------
    CalibrationResult

    Raises
    ------
    CalibrationError
        Fewer than :data:`MIN_POSES` usable poses (the message lists each pose's status),
        measurements of another camera size, a name in ``exclude`` that no pose has.
    """
    measurements = list(measurements)
    target = ChArUcoTarget() if target is None else target
    if not isinstance(target, ChArUcoTarget):
        raise CalibrationError(f"target: expected a ChArUcoTarget, got {type(target).__name__}")
    if not (isinstance(refine_corners, (int, np.integer)) and 0 <= refine_corners <= 10):
        raise CalibrationError(f"refine_corners: expected a number of rounds 0..10, got {refine_corners!r}")
    for k, m in enumerate(measurements):
        if not isinstance(m, PoseMeasurement):
            raise CalibrationError(f"measurements[{k}]: expected a PoseMeasurement, got {type(m).__name__}")
    camera_size = _check_size("camera_size", camera_size)
    projector_size = _check_size("projector_size", projector_size)
    exclude = set(exclude)
    unknown = exclude - {m.name for m in measurements}
    if unknown:
        raise CalibrationError(f"exclude: no pose is named {', '.join(sorted(unknown))}")
    used = []
    for m in measurements:
        if m.ok and m.image_size != camera_size:
            raise CalibrationError(f"pose {m.name}: images of {m.image_size[0]}x{m.image_size[1]}, the camera is "
                                   f"{camera_size[0]}x{camera_size[1]}")
        if m.ok and m.name not in exclude:
            used.append(m)
    if len(used) < MIN_POSES:
        listing = "; ".join(f"{m.name}: {'excluded' if m.name in exclude else m.status.value}"
                            + (f" ({m.reason})" if m.reason and m.name not in exclude else "") for m in measurements)
        raise CalibrationError(f"measurements: {len(used)} usable poses, at least {MIN_POSES} needed "
                               f"({listing or 'no poses'})")
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    corner_sets = [(m.object_points, m.camera_points, m.projector_points) for m in used]
    sol = _solve(corner_sets, camera_size, projector_size, flags, refine_intrinsics)
    for _ in range(int(refine_corners)):
        refined = []
        for m, old, pose in zip(used, corner_sets, sol.board_to_camera):
            cam = fronto_parallel_corners(m.coordinates.texture, target, m.ids, pose, sol.calibration.camera_matrix,
                                          sol.calibration.camera_distortion) if m.coordinates is not None else None
            if cam is None:
                refined.append(old)
                continue
            prj = map_to_projector(m.coordinates, cam, fit_radius=m.fit_radius,
                                   min_valid_fraction=m.min_valid_fraction)
            ok = np.isfinite(cam).all(axis=1) & np.isfinite(prj).all(axis=1)
            refined.append((m.object_points[ok], cam[ok], prj[ok]) if ok.sum() >= 6 else old)
        corner_sets = refined
        sol = _solve(corner_sets, camera_size, projector_size, flags, refine_intrinsics)
    calibration = sol.calibration
    per_pose = {}
    for m, (obj, cam, prj), pose in zip(used, corner_sets, sol.board_to_camera):
        xyz = obj @ pose[:3, :3].T + pose[:3, 3]
        per_pose[m.name] = (_rms(calibration.project_to_camera(xyz) - cam),
                            _rms(calibration.project_to_projector(xyz) - prj), len(obj))
    reports = []
    for m in measurements:
        if m.name in per_pose:
            ce, pe, n = per_pose[m.name]
            reports.append(PoseReport(m.name, PoseStatus.ok, "", n, ce, pe))
        elif m.name in exclude:
            reports.append(PoseReport(m.name, PoseStatus.excluded, "left out (exclude)", 0, math.nan, math.nan))
        else:
            reports.append(PoseReport(m.name, m.status, m.reason, 0, math.nan, math.nan))
    return CalibrationResult(calibration, sol.camera_rms_px, sol.projector_rms_px, sol.stereo_rms_px,
                             tuple(reports), sol.board_to_camera)


def calibrate_captures(captures, target: ChArUcoTarget, patterns: CalibrationPatterns, *, exclude=(),
                       fix_k3: bool = True, refine_intrinsics: bool = True, refine_corners: int = 2
                       ) -> CalibrationResult:
    """:func:`measure_pose` on each capture, then :func:`calibrate` (projector size from ``patterns``).

    Raises
    ------
    CalibrationError
        No captures, captures of different camera sizes, or what :func:`calibrate` raises.
    """
    captures = list(captures)
    if not captures:
        raise CalibrationError("captures: expected the captures of at least 3 target poses, got none")
    for k, c in enumerate(captures):
        if not isinstance(c, PoseCapture):
            raise CalibrationError(f"captures[{k}]: expected a PoseCapture, got {type(c).__name__}")
    shapes = {c.images.shape[1:] for c in captures}
    if len(shapes) > 1:
        raise CalibrationError(f"captures: expected images of one camera size, got {sorted(shapes)}")
    h, w = captures[0].images.shape[1:]
    names = [c.name for c in captures]
    if len(set(names)) != len(names):
        raise CalibrationError(f"captures: expected distinct pose names, got {names}")
    measurements = [measure_pose(c, target, patterns) for c in captures]
    return calibrate(measurements, (w, h), (patterns.width, patterns.height), target, exclude=exclude,
                     fix_k3=fix_k3, refine_intrinsics=refine_intrinsics, refine_corners=refine_corners)


def save_result(result: CalibrationResult, path: str | Path, report: str | Path | None = None) -> None:
    """Write the calibration file (shared/DESIGN.md keys plus the report keys) and, optionally,
    the report as JSON (``report``)."""
    if not isinstance(result, CalibrationResult):
        raise CalibrationError(f"result: expected a CalibrationResult, got {type(result).__name__}")
    def write_report(fs: cv2.FileStorage) -> None:
        fs.write("camera_rms_px", result.camera_rms_px)
        fs.write("projector_rms_px", result.projector_rms_px)
        fs.write("stereo_rms_px", result.stereo_rms_px)
        fs.startWriteStruct("poses", cv2.FileNode_SEQ)
        for p in result.poses:
            fs.startWriteStruct("", cv2.FileNode_MAP)
            fs.write("name", p.name)
            fs.write("status", p.status.value)
            fs.write("reason", p.reason)
            fs.write("n_features", int(p.n_features))
            fs.write("camera_rms_px", -1.0 if math.isnan(p.camera_rms_px) else p.camera_rms_px)
            fs.write("projector_rms_px", -1.0 if math.isnan(p.projector_rms_px) else p.projector_rms_px)
            fs.endWriteStruct()
        fs.endWriteStruct()

    save_calibration(result.calibration, path, extra=write_report)
    if report is not None:
        Path(report).write_text(json.dumps(result.as_dict(), indent=2) + "\n")
