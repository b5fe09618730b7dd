"""Absolute phase without a marker: the geometric constraint (An, Hyun & Zhang 2016).

When the working volume is known to lie between two depths, each camera pixel's
ray crosses it along a short segment, and the projector coordinate along that
segment (hence the absolute phase) runs over a known interval
``[Phi_min, Phi_max]``. The paper's minimum phase map ``Phi_min`` is the
absolute phase the projector throws on the nearest depth ``z_min``; the fringe
order of a pixel with wrapped phase ``phi`` is then

    k = ceil((Phi_min - phi) / 2 pi),    Phi = phi + 2 pi k,

which is right for every point of the volume as long as ``Phi_max - Phi_min``
is below ``2 pi``: the volume must be less than one fringe period deep along
every ray. Pixel by pixel, with no spatial unwrapping, so discontinuities and
isolated regions (fingers, a face's parts) cost nothing.

Here the window ``[Phi_min, Phi_min + 2 pi)`` is centred on the volume's
interval instead, ``k = round((Phi_mid - phi) / 2 pi)`` with
``Phi_mid = (Phi_min + Phi_max) / 2``: the same order for every point inside,
with the spare ``2 pi - (Phi_max - Phi_min)`` shared as a noise margin on both
sides rather than all beyond ``z_max``. Points whose absolute phase falls
outside ``[Phi_min - margin, Phi_max + margin]`` lie outside the volume and
are dropped.

The volume is a slab between two parallel planes: ``z_min <= z <= z_max`` in
the camera frame, or in an imported world frame (``calibration.world_to_camera``),
as given by a data set's authors (bsc-hand: ``z`` in [-110, 20] mm of its world
frame). Either way the phases are those of the exact camera and projector
models, lens distortion included.

References
----------
Y. An, J.-S. Hyun and S. Zhang, "Pixel-wise absolute phase unwrapping using
geometric constraints of structured light system", Optics Express 24(16),
18445-18459 (2016): the minimum phase map and the fringe order from it (the
window centred on the volume and the slab in a world frame are additions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rig.calibration import Calibration
from rig.decode.errors import DecodeError
from rig.decode.triangulate import _projector_coordinate, camera_ray_grid
from rig.patterns import PatternSpec

__all__ = ["DepthSlab", "depth_slab", "GeometricConstraint", "geometric_constraint", "fringe_order",
           "absolute_phase", "DEPTH_FRAMES"]

#: Frames a depth range can be given in.
DEPTH_FRAMES = ("camera", "world")
_TWO_PI = 2 * math.pi


@dataclass(frozen=True)
class DepthSlab:
    """The volume between two parallel planes, in the camera frame: ``low <= normal . X <= high`` (mm).

    Attributes
    ----------
    normal : (3,) float64, unit normal, camera frame
    low, high : float, mm
    frame : "camera" or "world", the frame the range was given in
    depth_range : (z_min, z_max) as given, mm
    """

    normal: np.ndarray
    low: float
    high: float
    frame: str
    depth_range: tuple[float, float]


def depth_slab(calibration: Calibration, depth_range: tuple[float, float], frame: str = "camera") -> DepthSlab:
    """The slab ``z_min <= z <= z_max`` of the camera frame, or of the calibration's world frame.

    Raises
    ------
    DecodeError
        A range with ``z_min >= z_max``, an unknown frame, or ``frame="world"`` with a
        calibration that has no ``world_to_camera``.
    """
    if frame not in DEPTH_FRAMES:
        raise DecodeError(f"depth_frame: expected one of {', '.join(DEPTH_FRAMES)}, got {frame!r}")
    try:
        z_min, z_max = (float(v) for v in depth_range)
    except (TypeError, ValueError) as exc:
        raise DecodeError(f"depth_range: expected (z_min, z_max) in mm, got {depth_range!r}") from exc
    if not (z_min < z_max and math.isfinite(z_min) and math.isfinite(z_max)):
        raise DecodeError(f"depth_range: expected finite z_min < z_max (mm), got {(z_min, z_max)}")
    if frame == "camera":
        if z_min <= 0:
            raise DecodeError(f"depth_range: expected 0 < z_min < z_max in the camera frame (mm), got {(z_min, z_max)}")
        return DepthSlab(np.array([0.0, 0.0, 1.0]), z_min, z_max, frame, (z_min, z_max))
    m = calibration.world_to_camera
    if m is None:
        raise DecodeError("depth_frame: 'world' needs a calibration with world_to_camera (an imported world frame), "
                          "this one has none")
    rot, t = m[:3, :3], m[:3, 3]
    # X_world = rot^-1 (X_cam - t): its z is rot^-1[2] . X_cam - rot^-1[2] . t
    row = np.linalg.inv(rot)[2]
    scale = float(np.linalg.norm(row))
    normal = row / scale
    offset = float(row @ t)
    return DepthSlab(normal, (z_min + offset) / scale, (z_max + offset) / scale, frame, (z_min, z_max))


@dataclass(frozen=True)
class GeometricConstraint:
    """The minimum phase map of a slab and what it takes to use it.

    Attributes
    ----------
    minimum_phase : (H, W) float32, rad, ``Phi_min``: the smaller absolute phase of the two points
        where the pixel's ray crosses the slab's planes; NaN where it doesn't cross both in front of both devices
    maximum_phase : (H, W) float32, rad, the larger one
    usable : (H, W) bool, the slab is less than one fringe deep along the ray (with the margin)
    margin : float, rad, noise margin on both sides of the interval
    camera_depth_range : (z_min, z_max), mm, camera z of the triangulation table: the slab's
        camera z over the image, widened by a third
    slab : DepthSlab
    """

    minimum_phase: np.ndarray
    maximum_phase: np.ndarray
    usable: np.ndarray
    margin: float
    camera_depth_range: tuple[float, float]
    slab: DepthSlab

    @property
    def phase_span(self) -> np.ndarray:
        """(H, W) float32, rad: ``Phi_max - Phi_min``, how deep the slab is in phase along each ray."""
        return self.maximum_phase - self.minimum_phase

    @property
    def centre_phase(self) -> np.ndarray:
        """(H, W) float32, rad: the middle of the slab's phase interval."""
        return 0.5 * (self.maximum_phase + self.minimum_phase)


def geometric_constraint(calibration: Calibration, spec: PatternSpec, depth_range: tuple[float, float],
                         frame: str = "camera", margin: float = 0.3) -> GeometricConstraint:
    """Precompute the minimum phase map of a depth range (An, Hyun & Zhang 2016).

    Parameters
    ----------
    calibration : Calibration
    spec : PatternSpec (pitch and orientation of the fringes)
    depth_range : (z_min, z_max), mm, in ``frame``
    frame : "camera" or "world" (the calibration's ``world_to_camera`` frame)
    margin : float, rad, > 0; the noise margin on each side: a pixel is usable when the slab spans
        at most ``2 pi - 2 margin`` of phase along its ray

    Raises
    ------
    DecodeError
        An invalid range or frame; a range deeper than one fringe along most rays (the message
        gives the span in fringes), or one no ray crosses.
    """
    if not (0 < margin < math.pi / 2):
        raise DecodeError(f"margin: expected a value in (0, pi/2) rad, got {margin}")
    slab = depth_slab(calibration, depth_range, frame)
    rays = camera_ray_grid(calibration)
    direction = np.concatenate([rays, np.ones(rays.shape[:2] + (1,))], axis=-1)
    along = direction @ slab.normal
    with np.errstate(divide="ignore", invalid="ignore"):
        z_low = slab.low / along
        z_high = slab.high / along
    phases = []
    for z in (z_low, z_high):
        coord = _projector_coordinate(calibration, spec.orientation, rays, np.where(z > 0, z, np.nan))
        phases.append(spec.absolute_phase(coord))
    lo = np.fmin(phases[0], phases[1])
    hi = np.fmax(phases[0], phases[1])
    crossed = np.isfinite(lo) & np.isfinite(hi) & (z_low > 0) & (z_high > 0)
    span = np.where(crossed, hi - lo, np.inf)
    usable = crossed & (span <= _TWO_PI - 2 * margin)
    if not crossed.any():
        raise DecodeError(f"depth_range: no camera ray crosses the slab {slab.depth_range} mm ({frame} frame) in "
                          "front of both devices")
    fringes = span[crossed] / _TWO_PI
    if usable.sum() < 0.5 * crossed.sum():
        raise DecodeError(
            f"depth_range: the range {slab.depth_range} mm ({frame} frame) spans {np.percentile(fringes, 5):.2f}-"
            f"{np.percentile(fringes, 95):.2f} fringes along the camera rays (5th-95th percentile); the geometric "
            f"constraint needs less than {(_TWO_PI - 2 * margin) / _TWO_PI:.2f} of a fringe: give a shallower range")
    z_all = np.concatenate([z_low[crossed], z_high[crossed]])
    z0, z1 = float(z_all.min()), float(z_all.max())
    # the triangulation table's fit needs a range of some depth (a few centimetres makes it singular);
    # the points outside the slab are dropped by the phase test anyway
    camera_range = (0.75 * z0, z1 / 0.75)
    nan = np.float32(np.nan)
    lo32 = np.where(crossed, lo, nan).astype(np.float32)
    hi32 = np.where(crossed, hi, nan).astype(np.float32)
    for arr in (lo32, hi32, usable):
        arr.setflags(write=False)
    return GeometricConstraint(minimum_phase=lo32, maximum_phase=hi32, usable=usable, margin=float(margin),
                               camera_depth_range=camera_range, slab=slab)


def fringe_order(wrapped_phase, constraint: GeometricConstraint) -> np.ndarray:
    """(H, W) int32: the fringe order ``k`` of each pixel, ``round((Phi_mid - phi) / 2 pi)``; 0 where not usable."""
    phi = np.asarray(wrapped_phase, np.float64)
    if phi.shape != constraint.minimum_phase.shape:
        raise DecodeError(f"wrapped_phase: expected shape {constraint.minimum_phase.shape}, got {phi.shape}")
    with np.errstate(invalid="ignore"):
        k = np.rint((constraint.centre_phase.astype(np.float64) - phi) / _TWO_PI)
    return np.where(constraint.usable & np.isfinite(k), k, 0).astype(np.int32)


def absolute_phase(wrapped_phase, constraint: GeometricConstraint, valid=None) -> np.ndarray:
    """(H, W) float32, rad: ``phi + 2 pi k`` from the constraint; NaN where the pixel is not usable, not
    ``valid``, or the phase falls outside ``[Phi_min - margin, Phi_max + margin]``."""
    phi = np.asarray(wrapped_phase, np.float64)
    k = fringe_order(phi, constraint)
    phase = phi + _TWO_PI * k
    ok = constraint.usable & np.isfinite(phase)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    with np.errstate(invalid="ignore"):
        ok &= (phase >= constraint.minimum_phase - constraint.margin) & (phase <= constraint.maximum_phase
                                                                         + constraint.margin)
    return np.where(ok, phase, np.nan).astype(np.float32)
