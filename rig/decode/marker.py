"""Finding the absolute-phase marker in the camera image.

The marker (see :mod:`rig.patterns`) is a cross centred on the projector pixel
``(u_m, v_m)`` inside which the fringe modulation is ``contrast`` times lower,
at the same average intensity: the data modulation ``B / A`` drops there by
exactly ``contrast``, whatever the albedo. Its centre lies on the projector
ray through ``(u_m, v_m)``, whose image in the camera is the *epipolar curve*
of the marker (a curve: the camera lens distorts it). The search:

1. **Candidates.** Along the epipolar curve (sampled every half pixel over
   the decoder's depth range), each unwrapped pixel proposes the fringe-order
   offset ``k`` that brings its absolute phase ``unwrapped + 2 pi k`` nearest
   to the marker's ``phi_m``: one hypothesis per fringe period along the curve,
   each placed where its absolute phase is nearest to ``phi_m`` (so the
   wrapped phase there agrees with the marker's known phase; when the cross's
   centre is in a shadow, at the nearest visible part of its arm).
2. **Shape test.** For each hypothesis, every pixel of the component in a
   window around the crossing is triangulated with it and projected into the
   projector (with its distortion), which gives the projector pixel it sees:
   so the expected footprint of the cross is known exactly, on any surface
   shape or tilt. The score compares ``B / A`` inside the footprint (away from
   its edges) with ``B / A`` around it: ``ratio = mean_in / mean_out`` is
   ``contrast`` for the right hypothesis and about 1 for the others (whose
   footprint is a fringe period away). ``score = (r0 - ratio) / (r0 - rm)``
   with ``rm`` and ``r0`` the ratios expected with and without the marker.
   With a linear projector they are ``contrast`` and 1. A projector gamma
   (``E = p ** gamma``, the calibration's ``projector_gamma``) darkens the
   cross's average too and makes ``B/A`` depend on the phase, so ``rm`` and
   ``r0`` come from the pattern levels (offset, modulation, contrast) through
   that response, weighted by where the footprint samples the phase, with the
   room light fitted to ``B/A`` around the footprint
   (:func:`expected_marker_ratios`). The unwrapper may cut such a darkened
   cross off its surface: usable pixels off the component take their phase
   from the nearest component pixel along the fringes.
   A hypothesis is tested only when both arms of the cross are seen in its
   footprint (at least ``_MIN_ARM_PIXELS`` each) and its inside holds at
   least a quarter of the pixels the best-seen hypothesis has; its score is
   the lowest of the whole cross's and each arm's (a cross darkens both arms;
   a dark streak on a face darkens one).
3. **Decision.** The marker is found when the best score is at least
   ``min_score`` and beats the runner-up by ``min_margin``; otherwise the
   result says why it was not. Without a calibrated gamma every gamma of
   :data:`GAMMA_RANGE` is tried and the one that brings the best score
   nearest 1 is kept for the decision.
4. **Further crosses.** The pattern's further crosses (``spec.marker.extra_centers``:
   by default on the forehead and the neck) each have their own epipolar curve
   (:class:`CrossCurve`, precomputed by :func:`marker_search`). After the links
   between components (:func:`rig.decode.components.anchor_components`), each
   unanchored component of at least ``min_component`` pixels that a further
   cross's curve crosses is searched for the crosses with the same candidates,
   shape test, scores and margins, restricted to that component, at the gamma
   the main cross was found with (:func:`find_component_markers`); a cross found
   there gives the component its own fringe order, and the components linked to
   it theirs (:func:`anchor_with_crosses`). Two crosses, or a cross and the
   links, that give one component different orders leave it out. When the main
   cross itself is not seen whole (beyond about 950 mm it lands on the face's left
   silhouette, where its vertical arm has no usable fringes), every component on a
   further cross's curve is searched the same way, with the gamma unknown as for the
   main cross, and the largest one a cross anchors takes the main cross's place
   (:func:`find_further_marker`). On 34
   simulated head poses the right hypotheses on the neck scored 0.96-1.10, the
   wrong ones -0.10-0.32.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numba
import numpy as np

from rig.calibration import Calibration
from rig.decode._kernels import project_distorted
from rig.decode.components import AnchorSettings, ComponentAnchors, anchor_components
from rig.decode.errors import DecodeError
from rig.decode.fringe import shift_pseudo_inverse
from rig.decode.triangulate import PhaseToDepth, pixel_to_normalized, undistort_normalized
from rig.patterns import Orientation, PatternSpec

#: pixels searched along the fringes for a component pixel to carry the phase to an off-component pixel
_ALONG = 24

__all__ = ["MarkerResult", "MarkerSearch", "CrossCurve", "marker_search", "find_marker", "modulation_ratio_model",
           "expected_marker_ratios", "GAMMA_RANGE", "ComponentMarkers", "find_component_markers", "CrossAnchoring",
           "anchor_with_crosses", "find_further_marker", "VIA_CROSS"]


class MarkerResult(NamedTuple):
    """Outcome of the marker search.

    Attributes
    ----------
    found : bool
    pixel : (x, y) float camera pixel of the marker centre (distorted image), NaN when not found
    score : float, ``(1 - ratio) / (1 - contrast)`` of the best hypothesis (1: a perfect cross;
        0: no drop of the modulation ratio); NaN when there was no candidate
    ratio : float, measured ``B/A`` inside the footprint over ``B/A`` around it
    fringe_offset : int, ``k``: absolute phase = unwrapped phase + 2 pi k, for ``component``
    component : int, the unwrap component the marker lies on (0 when not found)
    n_candidates : int, hypotheses tested
    runner_up_score : float, score of the second-best hypothesis (NaN if none)
    reason : str, empty when found, otherwise why not
    expected_ratio : float, the ratio the marker would give at the best hypothesis (see
        :func:`expected_marker_ratios`); NaN when nothing was tested
    gamma : float, the projector gamma of that expectation (the calibration's, or the best fit
        of :data:`GAMMA_RANGE` when it has none); NaN when nothing was tested
    """

    found: bool
    pixel: tuple[float, float]
    score: float
    ratio: float
    fringe_offset: int
    component: int
    n_candidates: int
    runner_up_score: float
    reason: str
    expected_ratio: float = math.nan
    gamma: float = math.nan

    @classmethod
    def not_found(cls, reason: str, n_candidates: int = 0) -> "MarkerResult":
        """No marker, for ``reason``, after testing ``n_candidates`` hypotheses (none scored)."""
        return cls(False, (math.nan, math.nan), math.nan, math.nan, 0, 0, n_candidates, math.nan, reason)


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
        components anchored, and leaves out those where a cross and the links disagree (about 0.8 ms
        a set when the neck is in view and linked by its shadow); False: only the unanchored ones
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
    ``B/A`` is derived (a gamma above 1 darkens the cross's average too, so its ratio is above
    ``contrast``: about 0.63 at 1.8, 0.68 at 2.2 on a frontal board). ``"search"`` tries every gamma
    of :data:`GAMMA_RANGE` and keeps the one that explains the darkest footprint best (on the
    simulated rig, as reliable as the known gamma; a measured gamma, ``rig calibrate-phase``, is
    still the safer ground).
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
                        projector_matrix=calibration.projector_matrix, projector_distortion=calibration.projector_distortion,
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


@numba.njit(cache=True, nogil=True, inline="always")
def _carried_phase(y, x, comp, k, phi_pad, lab_pad, ord_pad, comp_of, total_off, vertical):
    """The absolute phase (with offset ``k``) of usable pixel (y, x) off the components: the nearest
    pixel along the fringes (within ``_ALONG`` pixels) of component ``comp`` (any component for
    ``comp`` < 0), plus the wrapped step between the two. Returns (phase, its component), (NaN, 0)
    when there is none."""
    hp, wp = lab_pad.shape
    two_pi = 2 * math.pi
    for d in range(1, _ALONG + 1):
        for sgn in (-1, 1):
            yy = y + sgn * d if vertical else y
            xx = x if vertical else x + sgn * d
            if not (1 <= xx < wp - 1 and 1 <= yy < hp - 1):
                continue
            lq = lab_pad[yy, xx]
            if lq > 0 and comp_of[lq] > 0 and (comp < 0 or comp_of[lq] == comp):
                step = phi_pad[y, x] - phi_pad[yy, xx]
                step -= two_pi * math.floor(step / two_pi + 0.5)
                return phi_pad[yy, xx] + two_pi * (ord_pad[yy, xx] + total_off[lq] + k) + step, comp_of[lq]
    return np.nan, 0


@numba.njit(cache=True, nogil=True)
def _curve_candidates(curve, phi_pad, lab_pad, ord_pad, comp_of, total_off, marker_phase, out_pos, out_comp, out_k,
                      out_sample, valid_pad, vertical, only):
    """Hypotheses (component, offset k) from the unwrapped pixels along the curve.

    Every unwrapped pixel on the curve proposes the k that brings its absolute phase nearest
    to the marker's; each (component, k) is kept once, at the sample where that absolute phase
    is nearest (the cross centre, or the nearest visible part of its arm when the centre itself
    is in a shadow). A usable pixel off the components (``valid_pad``: the cross, cut out of its
    surface under a projector gamma) takes its phase and component from the nearest component
    pixel along the fringes (within ``_ALONG`` pixels). ``only`` > 0: only the hypotheses of that
    component (its pixels, and the usable pixels whose nearest component pixel is one of its).
    Returns the number of hypotheses."""
    hp, wp = phi_pad.shape
    n = curve.shape[0]
    two_pi = 2 * math.pi
    m = 0
    best = np.full(out_comp.size, np.inf)
    for s in range(n):
        x = int(math.floor(curve[s, 0] + 0.5)) + 1
        y = int(math.floor(curve[s, 1] + 0.5)) + 1
        if not (1 <= x < wp - 1 and 1 <= y < hp - 1):
            continue
        lp = lab_pad[y, x]
        c = comp_of[lp] if lp > 0 else 0
        if c > 0:
            if only > 0 and c != only:
                continue
            phase_rel = phi_pad[y, x] + two_pi * (ord_pad[y, x] + total_off[lp])
        else:
            if valid_pad[y, x] == 0:
                continue
            phase_rel, c = _carried_phase(y, x, -1, 0, phi_pad, lab_pad, ord_pad, comp_of, total_off, vertical)
            if not (phase_rel == phase_rel) or (only > 0 and c != only):
                continue
        k = int(math.floor((marker_phase - phase_rel) / two_pi + 0.5))
        residual = abs(marker_phase - (phase_rel + two_pi * k))
        q = 0
        while q < m and not (out_comp[q] == c and out_k[q] == k):
            q += 1
        if q == m:
            if m >= out_comp.size:
                continue
            m += 1
            out_comp[q] = c
            out_k[q] = k
        if residual < best[q]:
            best[q] = residual
            out_pos[q, 0] = curve[s, 0]
            out_pos[q, 1] = curve[s, 1]
            out_sample[q] = s
    return m


@numba.njit(cache=True, nogil=True)
def _footprint_ratio(x0, y0, hx, hy, comp, k, phi_pad, lab_pad, ord_pad, comp_of, total_off, mod_pad, avg_pad,
                     valid_pad, table, vertical, pitch, kp, dist, rot, trans, center_u, center_v, half_len, half_wid,
                     hist_in, hist_out, arm_sum, own):
    """Mean B/A inside the cross footprint (with margins) and around it, for one hypothesis.

    Usable pixels off the component (``valid_pad`` non-zero: the cross itself, cut out of its
    surface by the unwrapper when the projector's gamma darkens it) take their absolute phase
    from the nearest pixel of the component along the fringes (within ``_ALONG`` pixels).

    ``hist_in`` ((2, B) float64, zeroed here; row 0: the horizontal arm with the centre, row 1: the
    vertical arm beyond the centre) and ``hist_out`` ((B,)) count the pixels inside / around the
    footprint per bin of their wrapped phase (bin ``b`` centred at ``-pi + (b + 0.5) 2 pi / B``):
    with a projector gamma, ``B/A`` depends on the phase, and the expected ratio on where the
    footprint samples it.

    ``arm_sum`` ((2,) float64, zeroed here) gets the sum of ``B/A`` over each arm's pixels.

    ``own``: leave out the pixels of the other components, and the usable pixels off the
    components whose nearest component pixel along the fringes is another component's (a search
    restricted to one component, whose footprint must not borrow another surface's cross).

    Returns (mean_in, mean_out, n_in, n_out)."""
    hp, wp = phi_pad.shape
    nb = hist_out.size
    hist_in[:] = 0.0
    hist_out[:] = 0.0
    arm_sum[:] = 0.0
    sum_in = 0.0
    sum_out = 0.0
    n_in = 0
    n_out = 0
    m_u_in, m_v_in = 1.0, 1.5  # a camera pixel spans ~1 projector column, ~2 rows (DLPC350 diamond rows)
    m_u_out, m_v_out = 2.5, 3.5
    box = half_len + 8.0
    i0 = max(1, int(y0 - hy) + 1)
    i1 = min(hp - 2, int(y0 + hy) + 1)
    j0 = max(1, int(x0 - hx) + 1)
    j1 = min(wp - 2, int(x0 + hx) + 1)
    for i in range(i0, i1 + 1):
        for j in range(j0, j1 + 1):
            a = avg_pad[i, j]
            if a <= 0:
                continue
            lp = lab_pad[i, j]
            if lp > 0 and comp_of[lp] == comp:
                order = ord_pad[i, j] + total_off[lp] + k
                phase = phi_pad[i, j] + 2 * math.pi * order
            else:
                if valid_pad[i, j] == 0:
                    continue
                if own:
                    if lp > 0 and comp_of[lp] > 0:
                        continue
                    phase, nearest = _carried_phase(i, j, -1, k, phi_pad, lab_pad, ord_pad, comp_of, total_off,
                                                    vertical)
                    if nearest != comp:
                        continue
                else:
                    phase = _carried_phase(i, j, comp, k, phi_pad, lab_pad, ord_pad, comp_of, total_off, vertical)[0]
                if not (phase == phase):
                    continue
            c = phase * pitch / (2 * math.pi)
            # the phase gives the projector column (row) exactly: outside the box, no need to triangulate
            if abs(c - (center_u if vertical else center_v)) > box:
                continue
            row = table[i - 1, j - 1]
            cs = row[6]
            if cs == 0:
                continue
            t = (c - row[5]) * cs
            if abs(t) > 1.0:
                continue
            z = (1 + row[4] * t) / (row[0] + t * (row[1] + t * (row[2] + t * row[3])))
            if not (z > 0):
                continue
            u, v, _ = project_distorted(z * row[7], z * row[8], z, rot, trans, kp, dist)
            if vertical:
                u = c  # the phase gives the column exactly; the projection gives the row
            else:
                v = c
            du = abs(u - center_u)
            dv = abs(v - center_v)
            if du > box or dv > box:
                continue
            ratio = mod_pad[i, j] / a
            inside = ((du <= half_wid - m_u_in and dv <= half_len - m_v_in)
                      or (dv <= half_wid - m_v_in and du <= half_len - m_u_in))
            wrapped = phase - 2 * math.pi * math.floor(phase / (2 * math.pi) + 0.5)
            b = min(max(int((wrapped + math.pi) * (nb / (2 * math.pi))), 0), nb - 1)
            if inside:
                sum_in += ratio
                n_in += 1
                arm = 1 if dv > half_wid else 0
                hist_in[arm, b] += 1.0
                arm_sum[arm] += ratio
                continue
            outside = not ((du <= half_wid + m_u_out and dv <= half_len + m_v_out)
                           or (dv <= half_wid + m_v_out and du <= half_len + m_u_out))
            if outside:
                sum_out += ratio
                n_out += 1
                hist_out[b] += 1.0
    mean_in = sum_in / n_in if n_in > 0 else np.nan
    mean_out = sum_out / n_out if n_out > 0 else np.nan
    return mean_in, mean_out, n_in, n_out


_N_TESTED = 4
#: fewest inside pixels a tested hypothesis needs, as a share of the most any tested one has
_MIN_INSIDE_SHARE = 0.25
#: pixels each arm of the cross needs inside a hypothesis's footprint for it to be tested
_MIN_ARM_PIXELS = 6


@numba.njit(cache=True, nogil=True)
def _centre_ratio(x0, y0, hx, hy, mod_pad, avg_pad, lab_pad, comp_of, comp, valid_pad):
    """Mean B/A in the 3x3 pixels at (x0, y0) (usable pixels of any component) over the mean B/A
    on the window's border ring (pixels of the component)."""
    hp, wp = mod_pad.shape
    ci = int(math.floor(y0 + 0.5)) + 1
    cj = int(math.floor(x0 + 0.5)) + 1
    s_in = 0.0
    n_in = 0
    for i in range(ci - 1, ci + 2):
        for j in range(cj - 1, cj + 2):
            if 1 <= i < hp - 1 and 1 <= j < wp - 1 and valid_pad[i, j] != 0 and avg_pad[i, j] > 0:
                s_in += mod_pad[i, j] / avg_pad[i, j]
                n_in += 1
    s_out = 0.0
    n_out = 0
    ry = max(2, int(hy))
    rx = max(2, int(hx))
    for k in range(32):
        a = 2 * math.pi * k / 32
        i = int(ci + ry * math.sin(a))
        j = int(cj + rx * math.cos(a))
        if 1 <= i < hp - 1 and 1 <= j < wp - 1 and lab_pad[i, j] > 0 and comp_of[lab_pad[i, j]] == comp \
                and avg_pad[i, j] > 0:
            s_out += mod_pad[i, j] / avg_pad[i, j]
            n_out += 1
    if n_in < 3 or n_out < 8 or s_out <= 0:
        return np.nan
    return (s_in / n_in) / (s_out / n_out)


@numba.njit(cache=True, nogil=True)
def _centre_ratios(pos, half, comps, n, mod_pad, avg_pad, lab_pad, comp_of, valid_pad):
    """(n,) float64: :func:`_centre_ratio` of the first ``n`` hypotheses (positions ``pos`` (., 2), window
    half sizes ``half`` (., 2), components ``comps``), in one call."""
    out = np.empty(n, np.float64)
    for c in range(n):
        out[c] = _centre_ratio(pos[c, 0], pos[c, 1], half[c, 0], half[c, 1], mod_pad, avg_pad, lab_pad, comp_of,
                               comps[c], valid_pad)
    return out


def modulation_ratio_model(levels: np.ndarray, pseudo_inverse: np.ndarray,
                           gamma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``B_E``, ``A_E`` and the measured phase of the projected light, for the response ``E = p ** gamma``.

    Parameters
    ----------
    levels : (N, S) float, pattern levels (fraction of full scale) of the N patterns at S true phases
    pseudo_inverse : (3, N) float, of the shift matrix (:func:`rig.decode.fringe.shift_pseudo_inverse`)
    gamma : float > 0

    Returns
    -------
    (B_E, A_E, phase): three (S,) float64: the N-step modulation and average of ``E``, and the
    wrapped phase (rad) the N-step formula gives. A pixel of albedo and shading ``c1`` and room
    light ``c0`` measures ``B / A = B_E / (c0 / c1 + A_E)``.
    """
    e = np.clip(np.asarray(levels, np.float64), 0.0, 1.0) ** float(gamma)
    a, c, s = np.asarray(pseudo_inverse, np.float64) @ e
    return np.hypot(c, s), a, np.arctan2(s, c)


def _binned_model(search: "MarkerSearch", gamma: float, nb: int):
    """Per m (outside, inside): the fine samples' ``B_E``, ``A_E`` and the phase bin the decoder files
    them in (its measured phase, less the linear-contrast error when the decoder corrects the phase).
    Kept in ``search.models``: it depends only on the patterns, the gamma and the bins."""
    key = (float(gamma), int(nb))
    if key not in search.models:
        search.models[key] = _make_binned_model(search, gamma, nb)
    return search.models[key]


def _make_binned_model(search: "MarkerSearch", gamma: float, nb: int):
    out = []
    be1, ae1, ph1 = modulation_ratio_model(search.levels_out, search.pseudo_inverse, gamma)
    true = -np.pi + (np.arange(ph1.size) + 0.5) * (2 * np.pi / ph1.size)
    error1 = np.angle(np.exp(1j * (ph1 - true)))  # the table the board would give, at measured phase ph1
    order = np.argsort(ph1)
    for levels in (search.levels_out, search.levels_in):
        be, ae, ph = modulation_ratio_model(levels, search.pseudo_inverse, gamma)
        if search.phase_corrected:
            ph = ph - np.interp(ph, ph1[order], error1[order], period=2 * np.pi)
        ph = np.angle(np.exp(1j * ph))
        b = np.clip(((ph + np.pi) * (nb / (2 * np.pi))).astype(np.int64), 0, nb - 1)
        out.append((be, ae, b, np.bincount(b, minlength=nb)))
    return out


def expected_marker_ratios(hist_in: np.ndarray, hist_out: np.ndarray, mean_out: float, gamma: float,
                           search: "MarkerSearch") -> tuple[float, float]:
    """``(r0, rm)``: the ratio ``mean_in / mean_out`` of ``B/A`` a hypothesis's footprint would
    measure without the marker and with it, for the projector response ``p ** gamma``.

    ``hist_in`` / ``hist_out`` ((B,) float) count the footprint's pixels per bin of the phase the
    decoder measured (a gamma bends it, so the model is binned the same way: by the phase the
    N-step formula gives, less the table's error when ``search.phase_corrected``). The room light
    over the projector's light, ``a = c0 / c1``, is the one that makes the model's mean ``B/A``
    around the footprint equal the measured ``mean_out`` (``a = 0`` when even that is below it).
    For ``gamma = 1`` the ratios are 1 and ``contrast`` whatever ``a``.
    """
    hist_in = np.asarray(hist_in, np.float64)
    hist_out = np.asarray(hist_out, np.float64)
    nb = hist_in.size
    (be1, ae1, b1, n1), (bem, aem, bm, nm) = _binned_model(search, gamma, nb)
    w_in = hist_in / hist_in.sum()
    w_out = hist_out / hist_out.sum()

    def binned(be, ae, b, n, a):
        q = be / (a + ae)
        total = np.bincount(b, weights=q, minlength=nb)
        return np.where(n > 0, total / np.maximum(n, 1), q.mean())  # an empty bin: the mean

    # the binned model without room light (a = 0) depends on the patterns, the gamma and the bins
    # only: kept in search.models with them
    key = ("no room light", float(gamma), int(nb))
    if key not in search.models:
        search.models[key] = (binned(be1, ae1, b1, n1, 0.0), binned(bem, aem, bm, nm, 0.0))
    dark1, darkm = search.models[key]

    def out_model(a: float) -> float:
        return float(w_out @ (dark1 if a == 0.0 else binned(be1, ae1, b1, n1, a)))

    a = 0.0
    # (a linear response gives the same ratios whatever the room light: no need to fit it)
    if gamma != 1.0 and out_model(0.0) > mean_out:
        lo, hi = 0.0, 100.0
        for _ in range(30):  # out_model decreases with a; 100 / 2**30 is far below what matters
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if out_model(mid) > mean_out else (lo, mid)
        a = 0.5 * (lo + hi)
    ref = out_model(a)
    if a == 0.0:
        return float(w_in @ dark1) / ref, float(w_in @ darkm) / ref
    return float(w_in @ binned(be1, ae1, b1, n1, a)) / ref, float(w_in @ binned(bem, aem, bm, nm, a)) / ref


#: projector gammas tried by ``marker_search(..., projector_gamma="search")`` (1: linear, 3: the most
#: a projector is expected to bend its levels)
GAMMA_RANGE = (1.0, 1.4, 1.8, 2.2, 2.6, 3.0)


def find_marker(search: MarkerSearch, phase_to_depth: PhaseToDepth, phi_pad: np.ndarray, mod_pad: np.ndarray,
                avg_pad: np.ndarray, lab_pad: np.ndarray, ord_pad: np.ndarray, comp_of: np.ndarray,
                total_off: np.ndarray, valid_pad: np.ndarray | None = None) -> MarkerResult:
    """Search the marker on the unwrapped components (padded decoder arrays; see the module docstring).

    ``valid_pad`` ((H+2, W+2), non-zero where the fringes are usable; None: only the components'
    pixels) lets the footprint test use the pixels the unwrapper cut off the component (the cross,
    under a projector gamma). The expected ratio comes from ``search.projector_gamma``; when that is
    None (``projector_gamma="search"``, the default for a calibration without a gamma), each gamma
    of :data:`GAMMA_RANGE` is tried and the one whose marker best explains the darkest footprint
    is kept (the runner-up is judged with the same gamma).
    """
    if valid_pad is None:
        valid_pad = np.zeros(lab_pad.shape, np.uint8)
    main = CrossCurve(search.center, search.marker_phase, search.curve, search.curve_depth, search.half_extent)
    return _find_cross(search, main, phase_to_depth, phi_pad, mod_pad, avg_pad, lab_pad, ord_pad, comp_of, total_off,
                       valid_pad, None, 0)


def _find_cross(search: MarkerSearch, cross: CrossCurve, phase_to_depth: PhaseToDepth, phi_pad, mod_pad, avg_pad,
                lab_pad, ord_pad, comp_of, total_off, valid_pad, gammas, only: int) -> MarkerResult:
    """One cross searched along its curve (see :func:`find_marker`); ``only`` > 0: only the
    hypotheses of that component. ``gammas`` None: the search's gamma (or the search over
    :data:`GAMMA_RANGE`), else the gammas to try."""
    cap = 256
    pos = np.empty((cap, 2), np.float64)
    comps = np.empty(cap, np.int64)
    ks = np.empty(cap, np.int64)
    samples = np.empty(cap, np.int64)
    vertical = search.orientation is Orientation.vertical
    n = _curve_candidates(cross.curve, phi_pad, lab_pad, ord_pad, comp_of, total_off, cross.marker_phase,
                          pos, comps, ks, samples, valid_pad, vertical, int(only))
    if n == 0:
        return MarkerResult.not_found("no unwrapped pixel along the marker's epipolar curve crosses the marker phase")
    # window size: the fronto-parallel box at the crossing's depth, enlarged for tilted surfaces
    idx = samples[:n]
    half = cross.half_extent[idx] * 1.6 + 4.0
    ratios = np.full(n, np.nan)
    # prescreen: the cross's centre darkens B/A at every pose; test the full footprint of the
    # few candidates whose centre is darkest relative to their surroundings
    pre = _centre_ratios(pos, half, comps, n, mod_pad, avg_pad, lab_pad, comp_of, valid_pad)
    tested = np.argsort(np.where(np.isfinite(pre), pre, np.inf))[:_N_TESTED]
    nb = _N_PHASE_BINS
    hist_in = np.zeros((2, nb))
    hist_out = np.zeros(nb)
    arm_sum = np.zeros(2)
    measured = []  # (candidate, hist_in, hist_out, mean_out, arm_sum, n_in)
    for c in tested:
        mean_in, mean_out, n_in, n_out = _footprint_ratio(
            pos[c, 0], pos[c, 1], half[c, 0], half[c, 1], comps[c], ks[c], phi_pad, lab_pad, ord_pad, comp_of,
            total_off, mod_pad, avg_pad, valid_pad, phase_to_depth.table, vertical, search.pitch,
            search.projector_matrix, search.projector_distortion, search.R, search.T, cross.center[0],
            cross.center[1], search.arm_length / 2, search.arm_width / 2, hist_in, hist_out, arm_sum, only > 0)
        if n_in >= 8 and n_out >= 20 and mean_out > 0:
            ratios[c] = mean_in / mean_out
            measured.append((int(c), hist_in.copy(), hist_out.copy(), float(mean_out), arm_sum.copy(), int(n_in)))
    # a hypothesis whose footprint holds a small fraction of the inside pixels the others see is
    # weak evidence (a wrong one at the edge of the true cross can dip on a few of its pixels)
    if measured:
        most = max(t[5] for t in measured)
        measured = [t[:5] for t in measured if t[5] >= _MIN_INSIDE_SHARE * most]
    if not measured:
        return MarkerResult.not_found(f"none of the {n} candidate positions has enough unwrapped pixels around it "
                                      "to test", n)
    if gammas is not None:
        return _decide(search, _best_gamma(search, tuple(gammas), measured, ratios, n), pos, ks, comps, ratios, n)
    if search.projector_gamma is not None:
        return _decide(search, _best_gamma(search, (search.projector_gamma,), measured, ratios, n), pos, ks, comps,
                       ratios, n)
    # gamma unknown: a linear projector first (one gamma to score, the common case), then the range
    found = _decide(search, _best_gamma(search, (1.0,), measured, ratios, n), pos, ks, comps, ratios, n)
    if found.found:
        return found
    return _decide(search, _best_gamma(search, GAMMA_RANGE, measured, ratios, n), pos, ks, comps, ratios, n)


def _best_gamma(search: MarkerSearch, gammas, measured, ratios: np.ndarray, n: int):
    """(gamma, scores (n,), expected ratios (n,)) of the gamma whose marker explains the best hypothesis best."""
    # per gamma: every measured hypothesis's score (r0 - ratio) / (r0 - rm): 0 without the marker, 1 with it
    trials = []
    for g in gammas:
        sc = np.full(n, -np.inf)
        expected = np.full(n, np.nan)
        for c, h_in, h_out, m_out, arms in measured:
            if min(h_in[0].sum(), h_in[1].sum()) < _MIN_ARM_PIXELS:
                continue  # both arms of the cross must be seen (a single dark streak is no cross)
            r0, rm = expected_marker_ratios(h_in.sum(axis=0), h_out, m_out, g, search)
            if not r0 - rm > 1e-3:
                continue
            sc[c] = (r0 - ratios[c]) / (r0 - rm)
            expected[c] = rm
            # a cross darkens both its arms: each must dip on its own
            for arm in (0, 1):
                n_arm = h_in[arm].sum()
                a0, am = expected_marker_ratios(h_in[arm], h_out, m_out, g, search)
                if a0 - am > 1e-3:
                    sc[c] = min(sc[c], (a0 - arms[arm] / n_arm / m_out) / (a0 - am))
        trials.append((g, sc, expected))
    # the gamma whose marker explains the best hypothesis best (its score nearest 1)
    return min(trials, key=lambda t: abs(float(np.max(t[1])) - 1.0))


def _decide(search: MarkerSearch, trial, pos: np.ndarray, ks: np.ndarray, comps: np.ndarray, ratios: np.ndarray,
            n: int) -> MarkerResult:
    """The marker found, or not and why, from the scores of one gamma."""
    g, scores, expected = trial
    order = np.argsort(-scores)
    best = int(order[0])
    runner = float(scores[order[1]]) if n > 1 and np.isfinite(scores[order[1]]) else math.nan
    best_score = float(scores[best])
    pixel = (float(pos[best, 0]), float(pos[best, 1]))
    if not np.isfinite(best_score):
        return MarkerResult.not_found(f"none of the {n} candidate positions has enough unwrapped pixels around it "
                                      "to test", n)
    margin_ok = not np.isfinite(runner) or best_score - runner >= search.min_margin
    gamma_note = (f"projector gamma {g:g}" if search.projector_gamma is not None
                  else f"projector gamma unknown, best fit {g:g}")
    if best_score < search.min_score or not margin_ok:
        why = (f"best candidate at ({pixel[0]:.1f}, {pixel[1]:.1f}) has score {best_score:.2f} "
               f"(ratio {ratios[best]:.2f}, expected {expected[best]:.2f} with the {gamma_note})")
        if not margin_ok:
            why += f", not clear of the runner-up ({runner:.2f})"
        else:
            why += f", below the minimum {search.min_score:.2f}"
        return MarkerResult(False, (math.nan, math.nan), best_score, float(ratios[best]), 0, 0, n, runner,
                            f"marker not found: {why}", float(expected[best]), float(g))
    return MarkerResult(True, pixel, best_score, float(ratios[best]), int(ks[best]), int(comps[best]), n, runner, "",
                        float(expected[best]), float(g))


class ComponentMarkers(NamedTuple):
    """Further crosses found on single components (:func:`find_component_markers`).

    Attributes
    ----------
    components : (M,) int64, the components a cross anchors (each once)
    offsets : (M,) int64, ``k`` of each: absolute phase = its relative phase + 2 pi k
    results : tuple of M MarkerResult, the cross that anchors each (the best-scored one where
        several agree)
    n_searched : int, (component, cross) pairs searched
    n_conflicting : int, components on which two crosses were found with different offsets (left out)
    """

    components: np.ndarray
    offsets: np.ndarray
    results: tuple
    n_searched: int
    n_conflicting: int


def find_component_markers(search: MarkerSearch, phase_to_depth: PhaseToDepth, phi_pad: np.ndarray,
                           mod_pad: np.ndarray, avg_pad: np.ndarray, lab_pad: np.ndarray, ord_pad: np.ndarray,
                           comp_of: np.ndarray, total_off: np.ndarray, valid_pad: np.ndarray | None,
                           components, gamma: float) -> ComponentMarkers:
    """Search each further cross (``search.extra``) on each of ``components`` alone.

    Each search is :func:`find_marker`'s (candidates along the cross's own epipolar curve, the
    footprint shape test, ``min_score`` and ``min_margin``) with the candidates restricted to the
    component (its pixels on the curve, and the usable pixels off the components whose nearest
    component pixel along the fringes is one of its), so each component that holds a cross finds
    its own fringe order.
    ``gamma`` is the projector gamma the main cross was found with (``MarkerResult.gamma``): one
    projector, one response. A component on which two crosses give different offsets is left out
    (and counted).

    Parameters
    ----------
    search : MarkerSearch
    phase_to_depth : PhaseToDepth
    phi_pad, mod_pad, avg_pad : (H+2, W+2) float32, padded wrapped phase (rad), ``B`` and ``A`` (DN)
    lab_pad, ord_pad : (H+2, W+2) int32, region label and fringe order of each padded pixel
    comp_of, total_off : (L + 1,) int32, component and order offset of each label
    valid_pad : (H+2, W+2) uint8 or None, usable pixels
    components : sequence of int, the components to search
    gamma : float > 0

    Returns
    -------
    ComponentMarkers
    """
    if not (isinstance(gamma, (int, float)) and math.isfinite(gamma) and gamma > 0):
        raise DecodeError(f"gamma: expected the positive projector gamma the main cross was found with, got {gamma!r}")
    if valid_pad is None:
        valid_pad = np.zeros(lab_pad.shape, np.uint8)
    found: dict[int, list[MarkerResult]] = {}
    n_searched = 0
    for c in components:
        c = int(c)
        for cross in search.extra:
            n_searched += 1
            r = _find_cross(search, cross, phase_to_depth, phi_pad, mod_pad, avg_pad, lab_pad, ord_pad, comp_of,
                            total_off, valid_pad, (float(gamma),), c)
            if r.found:
                found.setdefault(c, []).append(r)
    comps, offsets, results = [], [], []
    n_conflicting = 0
    for c, rs in found.items():
        if len({r.fringe_offset for r in rs}) > 1:
            n_conflicting += 1
            continue
        comps.append(c)
        offsets.append(rs[0].fringe_offset)
        results.append(max(rs, key=lambda r: r.score))
    return ComponentMarkers(np.asarray(comps, np.int64), np.asarray(offsets, np.int64), tuple(results), n_searched,
                            n_conflicting)


def find_further_marker(search: MarkerSearch, phase_to_depth: PhaseToDepth, phi_pad: np.ndarray,
                        mod_pad: np.ndarray, avg_pad: np.ndarray, valid_pad: np.ndarray, comp_pad: np.ndarray,
                        ord_pad: np.ndarray, n_components: int, sizes: np.ndarray) -> MarkerResult:
    """The absolute phase from a further cross when the main one is not seen whole.

    At some distances the main cross falls on a silhouette (the projector axis sweeps across the
    face with depth) and one of its arms off the surface, so :func:`find_marker` can't find it.
    Every component of at least ``search.min_component`` pixels that a further cross's curve
    crosses is searched for each further cross (:func:`find_marker`'s candidates, shape test,
    ``min_score`` and ``min_margin``, restricted to the component; the search's projector gamma,
    or the best of :data:`GAMMA_RANGE` when it has none). A component on which two crosses give
    different offsets is left out; of the others, the largest is the target: the result is its
    best-scored cross, with its offset and the gamma it was found with (the other components'
    crosses are then checked against the links by :func:`anchor_with_crosses`).

    Parameters
    ----------
    search, phase_to_depth : the decoder's
    phi_pad, mod_pad, avg_pad : (H+2, W+2) float32, padded wrapped phase (rad), ``B``, ``A`` (DN)
    valid_pad : (H+2, W+2) uint8, usable pixels
    comp_pad, ord_pad : (H+2, W+2) int32, component (1 .. n_components, 0: none) and fringe order
        of each pixel in its component's frame (not modified)
    n_components : int
    sizes : (n_components + 1,) int64, pixels of each component

    Returns
    -------
    MarkerResult of the target component (``found`` False, with the reason, when no further cross
    is found whole on any component)
    """
    n = int(n_components)
    sizes = np.asarray(sizes)
    if sizes.shape != (n + 1,):
        raise DecodeError(f"sizes: expected ({n + 1},) component sizes, got shape {sizes.shape}")

    if not search.extra or n < 1:
        return MarkerResult.not_found("the pattern has no further crosses" if not search.extra
                                      else "nothing could be unwrapped")
    touched = _on_further_curves(search, comp_pad, valid_pad, n)
    touched[0] = False
    wanted = np.flatnonzero(touched & (sizes >= search.min_component))
    if wanted.size == 0:
        return MarkerResult.not_found(f"no component of at least {search.min_component} px lies on a further "
                                      "cross's curve")
    identity = np.arange(n + 1, dtype=np.int32)
    no_offset = np.zeros(n + 1, np.int32)
    found: dict[int, list[MarkerResult]] = {}
    for c in wanted.tolist():
        for cross in search.extra:
            r = _find_cross(search, cross, phase_to_depth, phi_pad, mod_pad, avg_pad, comp_pad, ord_pad, identity,
                            no_offset, valid_pad, None, int(c))
            if r.found:
                found.setdefault(int(c), []).append(r)
    agreed = {c: rs for c, rs in found.items() if len({r.fringe_offset for r in rs}) == 1}
    if not agreed:
        why = ("further crosses give different fringe orders on one component" if found
               else f"no further cross found on the {wanted.size} components on their curves")
        return MarkerResult.not_found(why)
    target = max(agreed, key=lambda c: int(sizes[c]))
    return max(agreed[target], key=lambda r: r.score)


class CrossAnchoring(NamedTuple):
    """The component anchoring after the further crosses (:func:`anchor_with_crosses`).

    Attributes
    ----------
    anchors : ComponentAnchors, the link anchoring with the crosses' components added (``via``
        :data:`VIA_CROSS` for a component a cross anchors, 1 for one linked to it: both stay apart
        from the main component until the decoder has filled the holes)
    markers : ComponentMarkers, what the search found
    n_marker_anchored : int, components anchored through a further cross (its own and those linked to it)
    n_confirmed : int, components that the links had anchored already, at the offset the cross gives
    n_conflicts : int, crosses whose offset the links (or another cross) contradict: neither is
        trusted, the component is left out
    """

    anchors: ComponentAnchors
    markers: ComponentMarkers
    n_marker_anchored: int
    n_confirmed: int
    n_conflicts: int


#: ``ComponentAnchors.via`` of a component anchored by a further cross of the marker
VIA_CROSS = 2


@numba.njit(cache=True, nogil=True)
def _component_sizes(comp_pad, n, wanted):
    """(n + 1,) int64: pixels of each component with ``wanted[c]`` (0 for the others)."""
    sizes = np.zeros(n + 1, np.int64)
    flat = comp_pad.ravel()
    for x in range(flat.size):
        c = flat[x]
        if 0 < c <= n and wanted[c]:
            sizes[c] += 1
    return sizes


def _on_further_curves(search: MarkerSearch, comp_pad: np.ndarray, valid_pad: np.ndarray, n: int) -> np.ndarray:
    """(n + 1,) bool: the components some further cross's curve crosses (:func:`_touched`), the only
    ones a further cross can anchor."""
    touched = np.zeros(n + 1, np.bool_)
    for cross in search.extra:
        _touched(cross.curve, comp_pad, valid_pad, n, touched)
    return touched


@numba.njit(cache=True, nogil=True)
def _touched(curve, comp_pad, valid_pad, n, out):
    """Mark in ``out`` ((n + 1,) bool) the components of the pixels along ``curve`` ((S, 2) camera
    x, y) and of the component pixels up to ``_ALONG`` rows above and below a usable pixel
    off the components there (the cross cut out of its surface)."""
    hp, wp = comp_pad.shape
    x_last = -1
    y_last = -1
    for s in range(curve.shape[0]):
        x = int(math.floor(curve[s, 0] + 0.5)) + 1
        y = int(math.floor(curve[s, 1] + 0.5)) + 1
        if x == x_last and y == y_last:
            continue  # (the samples are half a pixel apart: the pixel of the last one, marked already)
        x_last = x
        y_last = y
        if not (1 <= x < wp - 1 and 1 <= y < hp - 1):
            continue
        c = comp_pad[y, x]
        if 0 < c <= n:
            out[c] = True
        elif valid_pad[y, x] != 0:
            for d in range(-_ALONG, _ALONG + 1):
                yy = y + d
                if 1 <= yy < hp - 1:
                    c = comp_pad[yy, x]
                    if 0 < c <= n:
                        out[c] = True
            for d in range(-_ALONG, _ALONG + 1):
                xx = x + d
                if 1 <= xx < wp - 1:
                    c = comp_pad[y, xx]
                    if 0 < c <= n:
                        out[c] = True


def _single_anchor(n: int, c: int, k: int) -> ComponentAnchors:
    """ComponentAnchors of component ``c`` alone at offset ``k``."""
    offsets = np.zeros(n + 1, np.int32)
    offsets[c] = k
    anchored = np.zeros(n + 1, bool)
    anchored[c] = True
    return ComponentAnchors(offsets=offsets, anchored=anchored, n_anchored=1, votes=np.zeros(n + 1, np.int64),
                            dissent=np.zeros(n + 1), residual=np.zeros(n + 1), via=np.full(n + 1, -1, np.int8))


def anchor_with_crosses(search: MarkerSearch, phase_to_depth: PhaseToDepth, phi_pad: np.ndarray,
                        mod_pad: np.ndarray, avg_pad: np.ndarray, valid_pad: np.ndarray, comp_pad: np.ndarray,
                        ord_pad: np.ndarray, n_components: int, anchors: ComponentAnchors, main_component: int,
                        gamma: float, ordering: int, shadow_side: int, settings: AnchorSettings, *,
                        row_lo: np.ndarray, row_hi: np.ndarray) -> CrossAnchoring:
    """Anchor the components the main cross and the links miss with the further crosses.

    Every component that the links (``anchors``, from
    :func:`rig.decode.components.anchor_components`) did not anchor, that a further cross's
    epipolar curve crosses and that has at least ``search.min_component`` pixels is searched for a
    further cross (:func:`find_component_markers`). It takes the cross's offset, and the
    components linked to it (``anchor_components`` from it: its islands, the surfaces behind its
    shadows) theirs; a group that contradicts an anchored component or another cross is left out.
    With ``search.check_anchored`` the components the links anchored are searched as well: a cross
    must give the links' offset there, else neither is trusted and the component is left out.

    Parameters
    ----------
    search, phase_to_depth, phi_pad, mod_pad, avg_pad, valid_pad, comp_pad, ord_pad, n_components :
        as for :func:`find_further_marker`
    anchors : ComponentAnchors from the main cross's component
    main_component : int, the main cross's component
    gamma : float, the projector gamma the main cross was found with
    ordering, shadow_side, settings : as for ``anchor_components``
    row_lo, row_hi : (H+2,) int64, first and last usable column of each padded row

    Returns
    -------
    CrossAnchoring
    """
    n = int(n_components)
    none = ComponentMarkers(np.zeros(0, np.int64), np.zeros(0, np.int64), (), 0, 0)
    if not search.extra or n < 2:
        return CrossAnchoring(anchors, none, 0, 0, 0)
    touched = _on_further_curves(search, comp_pad, valid_pad, n)
    touched[main_component] = False
    if not search.check_anchored:
        touched &= ~anchors.anchored
    if not touched.any():
        return CrossAnchoring(anchors, none, 0, 0, 0)
    wanted = np.flatnonzero(_component_sizes(comp_pad, n, touched) >= search.min_component)
    if wanted.size == 0:
        return CrossAnchoring(anchors, none, 0, 0, 0)
    identity = np.arange(n + 1, dtype=np.int32)
    markers = find_component_markers(search, phase_to_depth, phi_pad, mod_pad, avg_pad, comp_pad, ord_pad, identity,
                                     np.zeros(n + 1, np.int32), valid_pad, wanted, gamma)
    n_conflicts = markers.n_conflicting
    if markers.components.size == 0:
        return CrossAnchoring(anchors, markers, 0, 0, n_conflicts)
    offsets = anchors.offsets.copy()
    anchored = anchors.anchored.copy()
    votes, dissent, residual, via = (anchors.votes.copy(), anchors.dissent.copy(), anchors.residual.copy(),
                                     anchors.via.copy())
    n_confirmed = 0
    distrusted = np.zeros(n + 1, bool)
    groups = []  # (cross component, its group's ComponentAnchors)
    for c, k in zip(markers.components.tolist(), markers.offsets.tolist()):
        if anchors.anchored[c]:
            if int(anchors.offsets[c]) == k:
                n_confirmed += 1
            else:  # the links and the cross disagree: trust neither
                n_conflicts += 1
                anchored[c] = False
                distrusted[c] = True
            continue
        groups.append((c, k))
    # the links from a cross's component: needed only where components are left that neither the
    # links from the main cross nor a cross anchor (the links are symmetric, so a component linked to
    # an anchored one is anchored already)
    lone = ~anchors.anchored
    lone[0] = False
    lone[[c for c, _ in groups]] = False
    for a, (c, k) in enumerate(groups):
        if lone.any():
            group = anchor_components(phi_pad, mod_pad, avg_pad, valid_pad, comp_pad, ord_pad, n, c, k, ordering,
                                      shadow_side, settings, row_lo=row_lo, row_hi=row_hi)
        else:
            group = _single_anchor(n, c, k)
        groups[a] = (c, group)
    # a group must agree with the link anchoring and with every other group wherever they meet
    bad = set()
    for a, (c, g) in enumerate(groups):
        if (g.anchored & anchors.anchored & (g.offsets != anchors.offsets)).any():
            bad.add(a)
        for b in range(a + 1, len(groups)):
            h = groups[b][1]
            if (g.anchored & h.anchored & (g.offsets != h.offsets)).any():
                bad.update((a, b))
    n_conflicts += len(bad)
    n_marker = 0
    for a, (c, g) in enumerate(groups):
        if a in bad:
            continue
        new = g.anchored & ~anchored & ~distrusted
        offsets[new] = g.offsets[new]
        votes[new], dissent[new], residual[new] = g.votes[new], g.dissent[new], g.residual[new]
        via[new] = 1
        via[c] = VIA_CROSS
        anchored[new] = True
        n_marker += int(new.sum())
    via[~anchored] = -1
    offsets[~anchored] = 0
    votes[~anchored] = 0
    out = ComponentAnchors(offsets=offsets, anchored=anchored, n_anchored=int(anchored.sum()), votes=votes,
                           dissent=dissent, residual=residual, via=via)
    return CrossAnchoring(out, markers, n_marker, n_confirmed, n_conflicts)
