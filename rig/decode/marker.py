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
   footprint is a fringe period away). ``score = (1 - ratio) / (1 - contrast)``.
3. **Decision.** The marker is found when the best score is at least
   ``min_score`` and beats the runner-up by ``min_margin``; otherwise the
   result says why it was not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from rig.calibration import Calibration
from rig.decode.errors import DecodeError
from rig.decode.triangulate import PhaseToDepth, pixel_to_normalized, undistort_normalized
from rig.patterns import Orientation, PatternSpec

__all__ = ["MarkerResult", "MarkerSearch", "marker_search", "find_marker"]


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


def marker_search(calibration: Calibration, spec: PatternSpec, depth_range: tuple[float, float], *,
                  min_score: float = 0.6, min_margin: float = 0.3) -> MarkerSearch:
    """Precompute the epipolar curve of the marker centre over ``depth_range`` (mm).

    Raises
    ------
    DecodeError
        If the specification has no marker, or the marker's epipolar curve misses the camera image.
    """
    if spec.marker is None:
        raise DecodeError("spec.marker: the pattern specification has no marker, so there is no absolute phase")
    m = spec.marker
    xd, yd = pixel_to_normalized(np.array([m.center], np.float64), calibration.projector_matrix)
    xn, yn = undistort_normalized(xd, yd, calibration.projector_distortion)
    if not (np.isfinite(xn).all() and np.isfinite(yn).all()):
        raise DecodeError("spec.marker.center: the projector lens model can't be inverted at the marker")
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
        raise DecodeError(f"calibration, spec.marker: the marker's epipolar curve over {z_min:g}-{z_max:g} mm "
                          "does not cross the camera image")
    curve, depth = curve[inside], depth[inside]
    # the cross's box on a fronto-parallel plane at each depth (arm ends through the projector)
    hl = m.arm_length / 2
    ends = np.array([[m.center[0] - hl, m.center[1]], [m.center[0] + hl, m.center[1]],
                     [m.center[0], m.center[1] - hl], [m.center[0], m.center[1] + hl]])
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
    return MarkerSearch(curve=curve, curve_depth=depth, half_extent=half,
                        marker_phase=float(spec.marker_absolute_phase()), contrast=float(m.contrast),
                        center=(float(m.center[0]), float(m.center[1])), arm_length=float(m.arm_length),
                        arm_width=float(m.arm_width), orientation=spec.orientation, pitch=float(spec.pitch),
                        projector_matrix=calibration.projector_matrix, projector_distortion=calibration.projector_distortion,
                        R=calibration.R, T=calibration.T, min_score=float(min_score), min_margin=float(min_margin))


@numba.njit(cache=True, nogil=True)
def _curve_candidates(curve, phi_pad, lab_pad, ord_pad, comp_of, total_off, marker_phase, out_pos, out_comp, out_k,
                      out_sample):
    """Hypotheses (component, offset k) from the unwrapped pixels along the curve.

    Every unwrapped pixel on the curve proposes the k that brings its absolute phase nearest
    to the marker's; each (component, k) is kept once, at the sample where that absolute phase
    is nearest (the cross centre, or the nearest visible part of its arm when the centre itself
    is in a shadow). Returns the number of hypotheses."""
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
        if lp <= 0:
            continue
        c = comp_of[lp]
        if c <= 0:
            continue
        phase_rel = phi_pad[y, x] + two_pi * (ord_pad[y, x] + total_off[lp])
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
                     table, vertical, pitch, kp, dist, rot, trans, center_u, center_v, half_len, half_wid):
    """Mean B/A inside the cross footprint (with margins) and around it, for one hypothesis.

    Returns (mean_in, mean_out, n_in, n_out)."""
    hp, wp = phi_pad.shape
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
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
            lp = lab_pad[i, j]
            if lp <= 0 or comp_of[lp] != comp:
                continue
            a = avg_pad[i, j]
            if a <= 0:
                continue
            order = ord_pad[i, j] + total_off[lp] + k
            phase = phi_pad[i, j] + 2 * math.pi * order
            c = phase * pitch / (2 * math.pi)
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
            X = z * row[7]
            Y = z * row[8]
            xp = rot[0, 0] * X + rot[0, 1] * Y + rot[0, 2] * z + trans[0]
            yp = rot[1, 0] * X + rot[1, 1] * Y + rot[1, 2] * z + trans[1]
            zp = rot[2, 0] * X + rot[2, 1] * Y + rot[2, 2] * z + trans[2]
            xn = xp / zp
            yn = yp / zp
            r2 = xn * xn + yn * yn
            rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = xn * rad + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
            yd = yn * rad + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
            u = kp[0, 0] * xd + kp[0, 1] * yd + kp[0, 2]
            v = kp[1, 1] * yd + kp[1, 2]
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
            if inside:
                sum_in += ratio
                n_in += 1
                continue
            outside = not ((du <= half_wid + m_u_out and dv <= half_len + m_v_out)
                           or (dv <= half_wid + m_v_out and du <= half_len + m_u_out))
            if outside:
                sum_out += ratio
                n_out += 1
    mean_in = sum_in / n_in if n_in > 0 else np.nan
    mean_out = sum_out / n_out if n_out > 0 else np.nan
    return mean_in, mean_out, n_in, n_out


_N_TESTED = 4


@numba.njit(cache=True, nogil=True)
def _centre_ratio(x0, y0, hx, hy, mod_pad, avg_pad, lab_pad, comp_of, comp):
    """Mean B/A in the 3x3 pixels at (x0, y0) over the mean B/A on the window's border ring."""
    hp, wp = mod_pad.shape
    ci = int(math.floor(y0 + 0.5)) + 1
    cj = int(math.floor(x0 + 0.5)) + 1
    s_in = 0.0
    n_in = 0
    for i in range(ci - 1, ci + 2):
        for j in range(cj - 1, cj + 2):
            if 1 <= i < hp - 1 and 1 <= j < wp - 1 and lab_pad[i, j] > 0 and comp_of[lab_pad[i, j]] == comp \
                    and avg_pad[i, j] > 0:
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


def find_marker(search: MarkerSearch, phase_to_depth: PhaseToDepth, phi_pad: np.ndarray, mod_pad: np.ndarray,
                avg_pad: np.ndarray, lab_pad: np.ndarray, ord_pad: np.ndarray, comp_of: np.ndarray,
                total_off: np.ndarray) -> MarkerResult:
    """Search the marker on the unwrapped components (padded decoder arrays; see the module docstring)."""
    cap = 256
    pos = np.empty((cap, 2), np.float64)
    comps = np.empty(cap, np.int64)
    ks = np.empty(cap, np.int64)
    samples = np.empty(cap, np.int64)
    n = _curve_candidates(search.curve, phi_pad, lab_pad, ord_pad, comp_of, total_off, search.marker_phase,
                          pos, comps, ks, samples)
    if n == 0:
        return MarkerResult(False, (math.nan, math.nan), math.nan, math.nan, 0, 0, 0, math.nan,
                            "no unwrapped pixel along the marker's epipolar curve crosses the marker phase")
    # window size: the fronto-parallel box at the crossing's depth, enlarged for tilted surfaces
    idx = samples[:n]
    half = search.half_extent[idx] * 1.6 + 4.0
    vertical = search.orientation is Orientation.vertical
    scores = np.full(n, -np.inf)
    ratios = np.full(n, np.nan)
    # prescreen: the cross's centre darkens B/A at every pose; test the full footprint of the
    # few candidates whose centre is darkest relative to their surroundings
    pre = np.array([_centre_ratio(pos[c, 0], pos[c, 1], half[c, 0], half[c, 1], mod_pad, avg_pad, lab_pad, comp_of,
                                  comps[c]) for c in range(n)])
    tested = np.argsort(np.where(np.isfinite(pre), pre, np.inf))[:_N_TESTED]
    for c in tested:
        mean_in, mean_out, n_in, n_out = _footprint_ratio(
            pos[c, 0], pos[c, 1], half[c, 0], half[c, 1], comps[c], ks[c], phi_pad, lab_pad, ord_pad, comp_of,
            total_off, mod_pad, avg_pad, phase_to_depth.table, vertical, search.pitch, search.projector_matrix,
            search.projector_distortion, search.R, search.T, search.center[0], search.center[1],
            search.arm_length / 2, search.arm_width / 2)
        if n_in >= 8 and n_out >= 20 and mean_out > 0:
            ratios[c] = mean_in / mean_out
            scores[c] = (1 - ratios[c]) / (1 - search.contrast)
    order = np.argsort(-scores)
    best = int(order[0])
    runner = float(scores[order[1]]) if n > 1 and np.isfinite(scores[order[1]]) else math.nan
    best_score = float(scores[best])
    pixel = (float(pos[best, 0]), float(pos[best, 1]))
    if not np.isfinite(best_score):
        return MarkerResult(False, (math.nan, math.nan), math.nan, math.nan, 0, 0, n, math.nan,
                            f"none of the {n} candidate positions has enough unwrapped pixels around it to test")
    margin_ok = not np.isfinite(runner) or best_score - runner >= search.min_margin
    if best_score < search.min_score or not margin_ok:
        why = (f"best candidate at ({pixel[0]:.1f}, {pixel[1]:.1f}) has score {best_score:.2f} "
               f"(ratio {ratios[best]:.2f}, expected {search.contrast:.2f})")
        if not margin_ok:
            why += f", not clear of the runner-up ({runner:.2f})"
        else:
            why += f", below the minimum {search.min_score:.2f}"
        return MarkerResult(False, (math.nan, math.nan), best_score, float(ratios[best]), 0, 0, n, runner,
                            f"marker not found: {why}")
    return MarkerResult(True, pixel, best_score, float(ratios[best]), int(ks[best]), int(comps[best]), n, runner, "")

