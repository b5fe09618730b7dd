"""The footprint test of one hypothesis: ``B/A`` inside the cross's expected footprint and around it."""

from __future__ import annotations

import math

import numba
import numpy as np

from rig.decode._kernels import project_distorted
from rig.decode.marker._candidates import _carried_phase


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
