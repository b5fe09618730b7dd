"""The evidence sweep of :func:`~rig.decode.components.anchor_components`: the estimates of the order
offset between two components along image rows (surface and shadow gaps) and columns (surface gaps),
and the exits of the components (see :mod:`rig.decode.components`)."""

from __future__ import annotations

import math

import numba
import numpy as np

from rig.decode._kernels import trailing_zeros

_TWO_PI = 2 * math.pi
_SURFACE = 0  # kinds of evidence
_SHADOW = 1


@numba.njit(cache=True, nogil=True)
def _wrap(d):
    return d - _TWO_PI * math.floor(d / _TWO_PI + 0.5)


@numba.njit(cache=True, nogil=True)
def _chain(phi, valid, lab, i0, j0, di, dj, n, max_jump, ordering):
    """Sum of the wrapped steps over n steps from (i0, j0) along (di, dj); NaN when a step is
    too large, against the ordering, or leaves the usable pixels."""
    s = 0.0
    i, j = i0, j0
    for _ in range(n):
        i2, j2 = i + di, j + dj
        if valid[i2, j2] == 0:
            return np.nan
        d = _wrap(phi[i2, j2] - phi[i, j])
        if abs(d) > max_jump:
            return np.nan
        if ordering != 0 and dj != 0 and d * ordering * dj < -0.1:
            return np.nan
        s += d
        i, j = i2, j2
    return s


@numba.njit(inline="always", cache=True)
def _r(phi, ordr, i, j):
    """Relative (unwrapped) phase of a labelled pixel."""
    return phi[i, j] + _TWO_PI * ordr[i, j]


@numba.njit(cache=True, nogil=True)
def _slope(phi, ordr, lab, i, j, di, dj, c):
    """Phase slope per pixel into (i, j) from up to 3 pixels of component c behind it (NaN if none)."""
    n = 0
    for s in range(1, 4):
        ii, jj = i - s * di, j - s * dj
        if lab[ii, jj] != c:
            break
        n = s
    if n == 0:
        return np.nan
    return (_r(phi, ordr, i, j) - _r(phi, ordr, i - n * di, j - n * dj)) / n


@numba.njit(inline="always", cache=True, nogil=True)
def _exits(c_last, c, last, t, max_gap, exit_from, exit_to, mx):
    """The exits of one step along a line from the labelled pixel at ``last`` (component ``c_last``;
    ``last`` < 0: none) to the one at ``t`` (component ``c``): where the component changes, the end of
    ``c_last``'s run and the start of ``c``'s, each with the component it meets within ``max_gap``
    (0: none). Returns the updated count ``mx`` (the caller checks that two more fit)."""
    if c_last != c:
        near = last >= 0 and t - last - 1 <= max_gap
        if c_last > 0:
            exit_from[mx] = c_last
            exit_to[mx] = c if near else 0
            mx += 1
        exit_from[mx] = c
        exit_to[mx] = c_last if near else 0
        mx += 1
    return mx


@numba.njit(inline="always", cache=True, nogil=True)
def _transition(phi, mod, avg, valid, lab, ordr, axis, line, last, t, c, max_gap, max_jump, lin_tol, shadow_min,
                shadow_ratio, ordering, shadow_side, sharp_ratio, min_run, out_a, out_b, out_e, out_kind, m):
    """The estimate of one step along a line, from the labelled pixel at ``last`` to the one at ``t``
    (component ``c``) across a gap of at most ``max_gap`` pixels; axis 0: along row ``line``, 1: along
    column ``line``. Returns the updated count m. The evidence loop calls it only for a step between
    two components across a gap (a few hundred on a face); the other steps (thousands) only record
    their exits (:func:`_exits`): at each of them the set-up of this inlined body with its ten arrays
    would cost more than the step itself."""
    cap = out_a.size
    di = 0 if axis == 0 else 1
    dj = 1 if axis == 0 else 0
    i = line if axis == 0 else t
    j = t if axis == 0 else line
    ia = line if axis == 0 else last
    ja = last if axis == 0 else line
    across = last >= 0 and t - last > 1 and t - last - 1 <= max_gap
    ca = lab[ia, ja] if across else c  # (c: no step to estimate)
    if ca != c and m < cap:
        gap = t - last - 1
        # the unusable run inside the gap
        n_bad = 0
        r0 = -1
        r1 = -1
        shadow_like = True
        for s in range(1, gap + 1):
            ii = ia + s * di
            jj = ja + s * dj
            if valid[ii, jj] == 0:
                n_bad += 1
                if r0 < 0:
                    r0 = s
                elif s != r1 + 1:
                    shadow_like = False  # two runs
                r1 = s
                a_px = avg[ii, jj]
                if a_px < shadow_min:
                    shadow_like = False
        e = np.nan
        kind = _SURFACE
        if n_bad == 0:
            chain = _chain(phi, valid, lab, ia, ja, di, dj, gap + 1, max_jump, ordering)
            sa = _slope(phi, ordr, lab, ia, ja, di, dj, ca)
            sb = _slope(phi, ordr, lab, i, j, -di, -dj, c)
            if not math.isnan(chain) and not math.isnan(sa) and not math.isnan(sb):
                sb = -sb
                pred = 0.5 * (sa + sb) * (gap + 1)
                if abs(chain - pred) <= lin_tol:
                    e = (_r(phi, ordr, ia, ja) + chain - _r(phi, ordr, i, j)) / _TWO_PI
        elif axis == 0 and shadow_like:
            # ends: the last usable pixels beside the run
            li, lj = ia + (r0 - 1) * di, ja + (r0 - 1) * dj
            ri, rj = ia + (r1 + 1) * di, ja + (r1 + 1) * dj
            ra_l = mod[li, lj] / max(avg[li, lj], 1e-3)
            ra_r = mod[ri, rj] / max(avg[ri, rj], 1e-3)
            lim = shadow_ratio * min(ra_l, ra_r)
            n_dark = 0
            for s in range(r0, r1 + 1):
                ii = ia + s * di
                jj = ja + s * dj
                if mod[ii, jj] > 2.0 * lim * avg[ii, jj]:
                    shadow_like = False
                if mod[ii, jj] <= lim * avg[ii, jj]:
                    n_dark += 1
            if 2 * n_dark < r1 - r0 + 1 or r1 - r0 + 1 < min_run:
                shadow_like = False
            # the shadowed surface's end (away from the projector) is a sharp edge of the
            # light; the occluder's end may fade out (grazing light)
            if shadow_side > 0:
                ui, uj, ra_s = li - 2 * di, lj - 2 * dj, ra_l
            else:
                ui, uj, ra_s = ri + 2 * di, rj + 2 * dj, ra_r
            if shadow_side == 0 or valid[ui, uj] == 0 or lab[ui, uj] <= 0:
                shadow_like = False
            elif ra_s < sharp_ratio * mod[ui, uj] / max(avg[ui, uj], 1e-3):
                shadow_like = False
            if shadow_like:
                cl = _chain(phi, valid, lab, ia, ja, di, dj, r0 - 1, max_jump, ordering)
                cr = _chain(phi, valid, lab, i, j, -di, -dj, gap - r1, max_jump, ordering)
                if not math.isnan(cl) and not math.isnan(cr):
                    pl = _r(phi, ordr, ia, ja) + cl
                    pr = _r(phi, ordr, i, j) + cr
                    # half a pixel on to the run's edges, with the local slopes
                    if valid[li - di, lj - dj] != 0:
                        pl += 0.5 * _wrap(phi[li, lj] - phi[li - di, lj - dj])
                    if valid[ri + di, rj + dj] != 0:
                        pr -= 0.5 * _wrap(phi[ri + di, rj + dj] - phi[ri, rj])
                    e = (pl - pr) / _TWO_PI
                    kind = _SHADOW
        if not math.isnan(e):
            out_a[m] = ca
            out_b[m] = c
            out_e[m] = e
            out_kind[m] = kind
            m += 1
    return m


@numba.njit(inline="always", cache=True, nogil=True)
def _clear_word_ends(flags, ja, jb):
    """Zero the bytes of the 8-byte words of ``flags`` (uint8) that hold [ja, jb) but lie outside it:
    they hold an earlier row's flags, and the set bytes of each word are visited by trailing zeros."""
    for x in range(ja & -8, ja):
        flags[x] = 0
    for x in range(jb, min((jb + 7) & -8, flags.size)):
        flags[x] = 0


@numba.njit(cache=True, nogil=True)
def _evidence(phi, mod, avg, valid, lab, ordr, max_gap, max_jump, lin_tol, shadow_min, shadow_ratio, ordering,
              shadow_side, sharp_ratio, min_run, use_columns, lo, hi, out_a, out_b, out_e, out_kind, exit_from,
              exit_to):
    """Estimates of k_b - k_a along rows (surface and shadow gaps) and columns (surface gaps), and
    the exits of the components: for every end of a component's run along a line, the component
    met within max_gap pixels beyond it (0: none, or the image border). Padded arrays (1-pixel
    border of unusable pixels); lo / hi: the first and last usable column of each padded row.
    One sweep in memory order, rows and columns together: per row, a branch-free pass flags the
    labelled pixels where a run along the row or the column starts or ends (the only places where
    something happens), then the flagged ones are visited in order. Returns (number of estimates,
    number of exits)."""
    hp, wp = phi.shape
    cap = out_a.size
    cap_x = exit_from.size
    m = 0
    mx = 0
    last_col = np.full(wp, -1, np.int64)  # per column: the last row of a run along it (its end)
    flag = np.zeros((wp + 7) // 8 * 8, np.uint8)
    words = flag.view(np.uint64)
    cols = np.uint8(1 if use_columns else 0)
    u1 = np.uint64(1)
    u3 = np.uint64(3)
    for i in range(1, hp - 1):
        last = -1  # the last pixel of a run along this row (its end)
        row = lab[i]
        up = lab[i - 1]
        down = lab[i + 1]
        ja = max(lo[i], 1)
        jb = min(hi[i], wp - 2) + 1
        if ja >= jb:
            continue  # (no usable pixel)
        # 1: a run starts along the row, 2: one ends, 4: a run starts along the column, 8: one ends
        for x in range(np.uint64(max(ja, 0)), np.uint64(max(jb, 0))):  # unsigned: no negative-index checks
            c = row[x]
            f = np.uint8(1 if c != row[x - u1] else 0) | np.uint8(2 if c != row[x + u1] else 0)
            f |= cols * (np.uint8(4 if c != up[x] else 0) | np.uint8(8 if c != down[x] else 0))
            flag[x] = f if c > 0 else np.uint8(0)
        # the flagged pixels in order: the set bytes of each word, lowest first
        _clear_word_ends(flag, ja, jb)
        for wi in range(ja >> 3, (jb + 7) >> 3):
            w = words[wi]
            while w != 0:
                b = trailing_zeros(w) >> u3
                f = np.uint8((w >> (b << u3)) & np.uint64(255))
                w &= ~(np.uint64(255) << (b << u3))
                j = wi * 8 + np.int64(b)
                c = row[j]
                if f & 1:
                    c_last = row[last] if last >= 0 else 0
                    if mx + 2 <= cap_x:
                        mx = _exits(c_last, c, last, j, max_gap, exit_from, exit_to, mx)
                    if c_last != c and last >= 0 and 1 < j - last <= max_gap + 1 and m < cap:
                        m = _transition(phi, mod, avg, valid, lab, ordr, 0, i, last, j, c, max_gap, max_jump, lin_tol,
                                        shadow_min, shadow_ratio, ordering, shadow_side, sharp_ratio, min_run, out_a,
                                        out_b, out_e, out_kind, m)
                if f & 2:
                    last = j
                if f & 4:
                    up_last = last_col[j]
                    c_last = lab[up_last, j] if up_last >= 0 else 0
                    if mx + 2 <= cap_x:
                        mx = _exits(c_last, c, up_last, i, max_gap, exit_from, exit_to, mx)
                    if c_last != c and up_last >= 0 and 1 < i - up_last <= max_gap + 1 and m < cap:
                        m = _transition(phi, mod, avg, valid, lab, ordr, 1, j, up_last, i, c, max_gap, max_jump,
                                        lin_tol, shadow_min, shadow_ratio, ordering, shadow_side, sharp_ratio, min_run,
                                        out_a, out_b, out_e, out_kind, m)
                if f & 8:
                    last_col[j] = i
        if last >= 0 and mx < cap_x:
            exit_from[mx] = row[last]
            exit_to[mx] = 0
            mx += 1
    if use_columns:
        for j in range(wp):
            if last_col[j] >= 0 and mx < cap_x:
                exit_from[mx] = lab[last_col[j], j]
                exit_to[mx] = 0
                mx += 1
    return m, mx
