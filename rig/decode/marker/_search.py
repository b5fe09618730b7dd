"""The marker search's set-up: the epipolar curves of the crosses and what the search precomputes
from the calibration and the pattern specification.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from rig.calibration import Calibration
from rig.decode.errors import DecodeError
from rig.decode.fringe import shift_pseudo_inverse
from rig.decode.triangulate import pixel_to_normalized, undistort_normalized
from rig.patterns import Orientation, PatternSpec


class CrossCurve(NamedTuple):
    """The epipolar curve of one cross of the marker.

    Attributes
    ----------
    center : (u, v) float, projector pixel of the cross's centre
    marker_phase : float, its absolute phase, rad
    curve : (S, 2) float64, camera pixels (x, y) along its epipolar curve, ~0.5 px apart
    curve_depth : (S,) float64, camera z (mm) of its projector ray at each sample
    half_extent : (S, 2) float64, half width and height (camera pixels) of its box on a
        fronto-parallel surface at that depth
    """

    center: tuple[float, float]
    marker_phase: float
    curve: np.ndarray
    curve_depth: np.ndarray
    half_extent: np.ndarray

@dataclass(frozen=True)
class MarkerSearch:
    """What the marker search precomputes from the calibration and the pattern specification.

    Attributes
    ----------
    curve : (S, 2) float64, camera pixels (x, y) along the marker's epipolar curve, ~0.5 px apart
    curve_depth : (S,) float64, camera z (mm) of the marker ray at each sample
    half_extent : (S, 2) float64, half width and height (camera pixels) of the cross's box
        on a fronto-parallel surface at that depth
    marker_phase : float, the marker's absolute phase, rad
    contrast : float, the marker's modulation contrast
    projector_gamma : float or None, the projector response ``p ** gamma`` the expected ratio is
        derived from; None: every gamma of :data:`GAMMA_RANGE` is tried
    levels_out, levels_in : (N, S) float64, the pattern levels (fraction of full scale) at S true
        phases over a period, outside the cross and inside it
    pseudo_inverse : (3, N) float64, of the shift matrix
    phase_corrected : bool, the decoder takes the phase-error table out of the phase before the search
    extra : tuple of CrossCurve, the further crosses (``spec.marker.extra_centers``) whose curve
        crosses the camera image, searched by :func:`find_component_markers`
    min_component : int, pixels; the smallest unwrapped component searched for a further cross
    check_anchored : bool, :func:`anchor_with_crosses` also searches the components the links between
        components anchored, and leaves out those where a cross and the links disagree (a further
        search a set when the neck is in view and linked by its shadow); False: only the unanchored
        ones
    """

    curve: np.ndarray
    curve_depth: np.ndarray
    half_extent: np.ndarray
    marker_phase: float
    contrast: float
    center: tuple[float, float]
    arm_length: float
    arm_width: float
    orientation: Orientation
    pitch: float
    projector_matrix: np.ndarray
    projector_distortion: np.ndarray
    R: np.ndarray
    T: np.ndarray
    min_score: float
    min_margin: float
    projector_gamma: float | None = None
    levels_out: np.ndarray | None = None
    levels_in: np.ndarray | None = None
    pseudo_inverse: np.ndarray | None = None
    phase_corrected: bool = False
    extra: tuple = ()
    min_component: int = 2000
    check_anchored: bool = False
    #: the binned B/A models by (gamma, bins), filled as the search needs them
    models: dict = field(default_factory=dict, compare=False, repr=False)

#: phase bins of the footprint's B/A model
_N_PHASE_BINS = 24
#: true phases per period of the B/A model
_N_MODEL_SAMPLES = 720

def _fine_levels(spec: PatternSpec, m: float) -> np.ndarray:
    """(N, S) pattern levels (fraction of full scale, quantized as projected) at ``_N_MODEL_SAMPLES``
    true phases over a period (sample ``i`` at ``-pi + (i + 0.5) 2 pi / S``), modulation ``m``."""
    centres = -np.pi + (np.arange(_N_MODEL_SAMPLES) + 0.5) * (2 * np.pi / _N_MODEL_SAMPLES)
    top = 2 ** spec.bit_depth - 1
    d = np.asarray(spec.shifts, np.float64)[:, None]
    p = np.clip(np.rint((spec.offset + spec.modulation * m * np.cos(centres[None, :] + d)) * top), 0, top)
    return np.rint(p * (255 / top)) / 255.0

def marker_search(calibration: Calibration, spec: PatternSpec, depth_range: tuple[float, float], *,
                  min_score: float = 0.6, min_margin: float = 0.3,
                  projector_gamma: float | str | None = None, phase_corrected: bool = False,
                  min_component: int = 2000, check_anchored: bool = False) -> MarkerSearch:
    """Precompute the epipolar curve of the marker centre over ``depth_range`` (mm), and those of
    the further crosses (``spec.marker.extra_centers``; one whose curve misses the camera image is
    left out).

    ``projector_gamma`` (default: the calibration's ``projector_gamma``; ``"search"`` when it has
    none) is the projector's response ``p ** gamma``, from which the marker's expected drop of
    ``B/A`` is derived (a gamma above 1 darkens the cross's average too, so its ratio lies above
    ``contrast``, and more so the larger the gamma). ``"search"`` tries every gamma of
    :data:`GAMMA_RANGE` and keeps the one that explains the darkest footprint best (a measured
    gamma, ``rig calibrate-phase``, is the safer ground).
    ``phase_corrected``: the decoder corrects the phase with the calibration's table before the
    search (the model's phase bins follow).
    ``min_component``: the smallest unwrapped component (pixels) searched for a further cross;
    ``check_anchored``: search the components the links anchored too, as a check of the links
    (see :func:`anchor_with_crosses`).

    Raises
    ------
    DecodeError
        If the specification has no marker, or the marker's epipolar curve misses the camera image.
    """
    if spec.marker is None:
        raise DecodeError("spec.marker: the pattern specification has no marker, so there is no absolute phase")
    if isinstance(min_component, bool) or not isinstance(min_component, (int, np.integer)) or min_component < 1:
        raise DecodeError(f"min_component: expected a positive number of pixels, got {min_component!r}")
    if projector_gamma is None:
        projector_gamma = "search" if calibration.projector_gamma is None else float(calibration.projector_gamma)
    if isinstance(projector_gamma, str):
        if projector_gamma != "search":
            raise DecodeError(f"projector_gamma: expected a gamma in (0.1, 10], None or 'search', got "
                              f"{projector_gamma!r}")
        projector_gamma = None
    elif not (isinstance(projector_gamma, (int, float)) and math.isfinite(projector_gamma)
              and 0.1 < projector_gamma <= 10.0):
        raise DecodeError(f"projector_gamma: expected a gamma in (0.1, 10], None or 'search', got {projector_gamma!r}")
    m = spec.marker
    main = _cross_curve(calibration, m.center, float(m.arm_length), depth_range)
    if main is None:
        z_min, z_max = depth_range
        raise DecodeError(f"calibration, spec.marker: the marker's epipolar curve over {z_min:g}-{z_max:g} mm "
                          "does not cross the camera image")
    extra = []
    for center in spec.marker_centers()[1:]:
        cross = _cross_curve(calibration, center, float(m.arm_length), depth_range)
        if cross is not None:  # a cross the camera can't see anchors nothing, but is no error
            extra.append(cross._replace(marker_phase=float(spec.absolute_phase(
                center[0] if spec.orientation is Orientation.vertical else center[1]))))
    curve, depth, half = main.curve, main.curve_depth, main.half_extent
    return MarkerSearch(curve=curve, curve_depth=depth, half_extent=half,
                        marker_phase=float(spec.marker_absolute_phase()), contrast=float(m.contrast),
                        center=(float(m.center[0]), float(m.center[1])), arm_length=float(m.arm_length),
                        arm_width=float(m.arm_width), orientation=spec.orientation, pitch=float(spec.pitch),
                        projector_matrix=calibration.projector_matrix,
                        projector_distortion=calibration.projector_distortion,
                        R=calibration.R, T=calibration.T, min_score=float(min_score), min_margin=float(min_margin),
                        projector_gamma=None if projector_gamma is None else float(projector_gamma),
                        levels_out=_fine_levels(spec, 1.0), levels_in=_fine_levels(spec, float(m.contrast)),
                        phase_corrected=bool(phase_corrected),
                        pseudo_inverse=shift_pseudo_inverse(spec.shifts), extra=tuple(extra),
                        min_component=int(min_component), check_anchored=bool(check_anchored))

def _cross_curve(calibration: Calibration, center, arm_length: float,
                 depth_range: tuple[float, float]) -> "CrossCurve | None":
    """The epipolar curve of one cross centred on projector pixel ``center`` (u, v) over
    ``depth_range`` (mm), with the half box of the cross at each sample; None when it misses the
    camera image (``marker_phase`` is left NaN for the caller).

    Raises
    ------
    DecodeError
        If the projector lens model can't be inverted at the centre, or its ray points away.
    """
    xd, yd = pixel_to_normalized(np.array([center], np.float64), calibration.projector_matrix)
    xn, yn = undistort_normalized(xd, yd, calibration.projector_distortion)
    if not (np.isfinite(xn).all() and np.isfinite(yn).all()):
        raise DecodeError(f"spec.marker: the projector lens model can't be inverted at the cross centred on {center}")
    ray_p = np.array([xn[0], yn[0], 1.0])
    r, t = calibration.R, calibration.T
    # X_cam(s) = R^T (s * ray_p - T); camera depth is linear in s
    origin = -r.T @ t
    direction = r.T @ ray_p
    if direction[2] <= 0:
        raise DecodeError("calibration: the marker's projector ray points away from the camera")
    z_min, z_max = depth_range
    # dense samples in depth, then resampled to ~0.5 px along the image curve
    z = np.linspace(z_min, z_max, 4001)
    s = (z - origin[2]) / direction[2]
    pts3 = origin[None, :] + s[:, None] * direction[None, :]
    px = calibration.project_to_camera(pts3)
    step = np.r_[0.0, np.cumsum(np.hypot(*np.diff(px, axis=0).T))]
    n = max(2, int(step[-1] / 0.5) + 1)
    arc = np.linspace(0.0, step[-1], n)
    curve = np.stack([np.interp(arc, step, px[:, 0]), np.interp(arc, step, px[:, 1])], axis=1)
    depth = np.interp(arc, step, z)
    w, h = calibration.camera_size
    inside = (curve[:, 0] >= 1) & (curve[:, 0] <= w - 2) & (curve[:, 1] >= 1) & (curve[:, 1] <= h - 2)
    if not inside.any():
        return None
    curve, depth = curve[inside], depth[inside]
    # the cross's box on a fronto-parallel plane at each depth (arm ends through the projector)
    hl = arm_length / 2
    cu, cv = float(center[0]), float(center[1])
    ends = np.array([[cu - hl, cv], [cu + hl, cv], [cu, cv - hl], [cu, cv + hl]])
    exd, eyd = pixel_to_normalized(ends, calibration.projector_matrix)
    exn, eyn = undistort_normalized(exd, eyd, calibration.projector_distortion)
    rays_p = np.stack([exn, eyn, np.ones(4)], axis=1)
    dirs = rays_p @ r  # rows: R^T ray
    zz = depth[:, None]
    ss = (zz - origin[2]) / dirs[None, :, 2]
    ends3 = origin[None, None, :] + ss[..., None] * dirs[None, :, :]
    ends_px = calibration.project_to_camera(ends3.reshape(-1, 3)).reshape(-1, 4, 2)
    half = np.stack([np.abs(ends_px[:, :, 0] - curve[:, None, 0]).max(axis=1),
                     np.abs(ends_px[:, :, 1] - curve[:, None, 1]).max(axis=1)], axis=1)
    return CrossCurve((cu, cv), math.nan, curve, depth, half)
