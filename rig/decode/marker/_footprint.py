"""The footprint test of one hypothesis: ``B/A`` inside the cross's expected footprint and around it."""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from rig.decode._kernels import project_distorted
from rig.decode.marker._candidates import _carried_phase


class Unwrapped(NamedTuple):
    """The decoder's padded (H+2, W+2) arrays after the unwrapping, as the footprint test reads them.

    The kernels take this and :class:`Projection` as plain tuples (``tuple(Unwrapped(...))``,
    unpacked in field order): numba types a plain tuple in C, a named one in Python, which costs
    microseconds a call."""

    phi_pad: np.ndarray  # float32, wrapped phase, rad
    mod_pad: np.ndarray  # float32, modulation B, DN
    avg_pad: np.ndarray  # float32, average intensity A, DN
    valid_pad: np.ndarray  # uint8, usable fringes (zeros: only the components' pixels count)
    lab_pad: np.ndarray  # int32, region label of each pixel (0: none)
    ord_pad: np.ndarray  # int32, fringe order in the label's frame
    comp_of: np.ndarray  # (L + 1,) int32, component of each label
    total_off: np.ndarray  # (L + 1,) int32, order offset from each label's frame to its component's


class Projection(NamedTuple):
    """How a camera pixel of known absolute phase maps to a projector pixel."""

    table: np.ndarray  # (H, W, 9) float32, PhaseToDepth.table: depth against projector coordinate, per pixel
    pitch: float  # projector pixels per fringe period
    vertical: bool  # vertical fringes: the phase gives the projector column (else the row)
    matrix: np.ndarray  # (3, 3) float64, projector camera matrix
    distortion: np.ndarray  # (5,) float64, projector lens distortion (OpenCV's k1 k2 p1 p2 k3)
    rotation: np.ndarray  # (3, 3) float64, R: X_projector = R X_camera + T
    translation: np.ndarray  # (3,) float64, T, mm


@numba.njit(cache=True, nogil=True, inline="always")
def _phase_bin(phase, nb):
    """The bin of the wrapped ``phase`` among ``nb`` over a period (bin b centred at
    ``-pi + (b + 0.5) 2 pi / nb``)."""
    wrapped = phase - 2 * math.pi * math.floor(phase / (2 * math.pi) + 0.5)
    return min(max(int((wrapped + math.pi) * (nb / (2 * math.pi))), 0), nb - 1)


@numba.njit(cache=True, nogil=True)
def _footprint_ratio(unwrapped, projection, cross, window, comp, k, own, hist_in, hist_out, arm_sum):
    """Mean B/A inside the cross footprint (with margins) and around it, for one hypothesis.

    Every pixel of the ``window`` (x0, y0, hx, hy: centre and half sizes, camera pixels) with an
    absolute phase under the hypothesis (component ``comp``, offset ``k``) in the
    :class:`Unwrapped` arrays ``unwrapped`` is triangulated and projected into the projector
    (:class:`Projection`), which gives the projector pixel it sees, and so whether it lies in the
    footprint of the ``cross`` (center_u, center_v, half_len, half_wid: projector pixels).
    Usable pixels off the component (``valid_pad`` non-zero: the cross itself, cut out of its
    surface by the unwrapper when the projector's gamma darkens it) take their absolute phase
    from the nearest pixel of the component along the fringes (:func:`_carried_phase`).

    ``hist_in`` ((2, B) float64, zeroed here; row 0: the horizontal arm with the centre, row 1: the
    vertical arm beyond the centre) and ``hist_out`` ((B,)) count the pixels inside / around the
    footprint per bin of their wrapped phase (:func:`_phase_bin`): with a projector gamma, ``B/A``
    depends on the phase, and the expected ratio on where the footprint samples it.

    ``arm_sum`` ((2,) float64, zeroed here) gets the sum of ``B/A`` over each arm's pixels.

    ``own``: leave out the pixels of the other components, and the usable pixels off the
    components whose nearest component pixel along the fringes is another component's (a search
    restricted to one component, whose footprint must not borrow another surface's cross).

    Returns (mean_in, mean_out, n_in, n_out)."""
    phi_pad, mod_pad, avg_pad, valid_pad, lab_pad, ord_pad, comp_of, total_off = unwrapped
    table, pitch, vertical, kp, dist, rot, trans = projection
    center_u, center_v, half_len, half_wid = cross
    x0, y0, hx, hy = window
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
            b = _phase_bin(phase, nb)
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


@numba.njit(cache=True, nogil=True)
def _footprint_ratios(unwrapped, projection, cross, pos, half, comps, ks, tested, own, hist_in, hist_out, arm_sum,
                      means, counts):
    """:func:`_footprint_ratio` of the hypotheses ``tested`` (indices into the positions ``pos``
    (., 2), window half sizes ``half`` (., 2), components ``comps`` and offsets ``ks``), in one
    call. The t-th gets ``hist_in[t]`` (2, B), ``hist_out[t]`` (B,), ``arm_sum[t]`` (2,), ``means[t]``
    (mean_in, mean_out) and ``counts[t]`` (n_in, n_out)."""
    for t in range(tested.size):
        c = tested[t]
        mean_in, mean_out, n_in, n_out = _footprint_ratio(unwrapped, projection, cross,
                                                          (pos[c, 0], pos[c, 1], half[c, 0], half[c, 1]), comps[c],
                                                          ks[c], own, hist_in[t], hist_out[t], arm_sum[t])
        means[t, 0] = mean_in
        means[t, 1] = mean_out
        counts[t, 0] = n_in
        counts[t, 1] = n_out
