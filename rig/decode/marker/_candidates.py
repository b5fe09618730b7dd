"""Candidates along a cross's epipolar curve: the hypotheses (component, fringe offset), the prescreen
at their centres, and the components a curve crosses.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from rig.decode.marker._search import MarkerSearch


#: pixels searched along the fringes for a component pixel to carry the phase to an off-component pixel
_ALONG = 24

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
