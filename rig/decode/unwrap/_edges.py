"""Stage 1 of the unwrapping: the reliability of each pixel and the edges between neighbours.

One pass over the rows gives each usable pixel its reliability bucket (``qbin``), each edge to
the right and below its fringe-order step (``kr``, ``kd``; ``_UNREL`` where unreliable) and the
cut flags of the pixels of unreliable edges (see :mod:`rig.decode.unwrap`).
"""

from __future__ import annotations

import numba
import numpy as np

from rig.decode._kernels import PI, TWO_PI
from rig.decode.unwrap._codes import _INVALID, _PHASE_CUT, _TEXTURE_CUT, _UNREL, N_BINS


@numba.njit(inline="always", fastmath=True, cache=True)
def _wr(d):
    """Wrap a difference of two wrapped phases (in [-2 pi, 2 pi]) to [-pi, pi]."""
    return d - TWO_PI if d > PI else (d + TWO_PI if d < -PI else d)


@numba.njit(inline="always", fastmath=True, cache=True)
def _valley(a_before, a, a_after, texture_step, texture_min):
    """1.0 when ``a`` lies below both its neighbours on a line, ``a_before`` and ``a_after`` (DN), by
    together more than the texture step (``texture_step * max(a_before, a_after)``, at least
    ``texture_min``), else 0.0: a one-pixel dark line, the two steps of a shading edge split
    between its two sides."""
    d1 = a_before - a
    d2 = a_after - a
    deep = d1 + d2 - max(texture_step * max(a_before, a_after), texture_min)
    return np.float32(1.0) if min(min(d1, d2), deep) > np.float32(0.0) else np.float32(0.0)  # branch-free


@numba.njit(inline="always", cache=True)
def _fill_outside(row, start, stop, value):
    """``value`` into ``row`` before ``start`` and from ``stop`` on (unsigned indices; the span
    [start, stop) is left as it is, an empty one when ``stop <= start``)."""
    for j in range(np.uint64(0), start):
        row[j] = value
    for j in range(max(stop, start), np.uint64(row.size)):
        row[j] = value


@numba.njit(cache=True, nogil=True)
def _row_spans(valid_pad, lo, hi):
    """First and last usable column of each row (lo > hi for an empty row)."""
    hp, wp = valid_pad.shape
    uw = np.uint64(wp)
    one = np.uint64(1)
    for i in range(hp):
        row = valid_pad[i]
        a = np.uint64(0)
        while a < uw and row[a] == 0:  # unsigned indices: no negative-index checks
            a += one
        b = uw
        while b > a and row[b - one] == 0:
            b -= one
        lo[i] = np.int64(a)
        hi[i] = np.int64(b) - 1


@numba.njit(fastmath=True, cache=True, nogil=True)
def _edges_kernel(phi_pad, valid_pad, avg_pad, use_texture, valleys, mod_pad, use_mod, ordering, ordering_c,
                  ordering_min, scale, max_jump, texture_step, texture_min, qbin_pad, kr_pad, kd_pad, cut_pad, lo, hi,
                  row_cut):
    """qbin (reliability bucket, 255: not unwrapped), kr / kd (order step to the right / below,
    _UNREL: unreliable) and cut flags, in one pass of branch-free row loops over the span of
    usable pixels of each row (lo, hi from _row_spans); qbin / kr / kd are written whole (_INVALID /
    _UNREL outside the spans), and so is cut_pad (0 outside the usable pixels); row_cut (hp,) gets
    the cut flags of each row or-ed together. Returns the box of the spans, rows i0..i1 and columns
    j0..j1 (i1 < i0: none)."""
    hp, wp = phi_pad.shape
    nb = N_BINS
    jump = np.float32(max_jump)
    tex = np.float32(texture_step)
    tmin = np.float32(texture_min)
    oc = np.float32(ordering_c)
    omin = np.float32(ordering_min)
    sgn = np.float32(ordering)
    sc2 = np.float32(scale * scale * 4.0)
    one = np.float32(1.0)
    zero = np.float32(0.0)
    u1 = np.uint64(1)
    u2 = np.uint64(2)
    inv = np.uint8(_INVALID)
    unrel = np.int8(_UNREL)
    half = np.float32(0.5)
    wh = np.zeros(wp, np.float32)
    wv_prev = np.zeros(wp, np.float32)
    wv_cur = np.zeros(wp, np.float32)
    w1_prev = np.zeros(wp, np.float32)
    w1_cur = np.zeros(wp, np.float32)
    w2_prev = np.zeros(wp, np.float32)
    w2_cur = np.zeros(wp, np.float32)
    fu = np.zeros(wp, np.float32)
    fr = np.zeros(wp, np.float32)
    fd = np.zeros(wp, np.float32)
    tips = np.zeros((wp + 7) // 8 * 8, np.uint8)  # spur tips (see below), read eight at a time
    tips64 = tips.view(np.uint64)
    u3 = np.uint64(3)
    u8 = np.uint64(8)
    ok_h = np.zeros(wp, np.float32)
    mod_ordering = ordering != 0 and use_mod
    use_valleys = valleys and use_texture >= 1
    us_prev = np.zeros(wp, np.float32)
    us_cur = np.zeros(wp, np.float32)
    vv_prev = np.zeros(wp, np.float32)
    vv_cur = np.zeros(wp, np.float32)
    bh_prev = np.zeros(wp, np.uint8)
    bh_cur = np.zeros(wp, np.uint8)
    bv_prev = np.zeros(wp, np.uint8)
    bv_cur = np.zeros(wp, np.uint8)
    for j in range(wp):
        fr[j] = np.float32(valid_pad[0, j])
        fd[j] = np.float32(valid_pad[1, j])
    # the columns [ja, jb] (below) of the last two rows: us / bh / bv are zero outside them
    pa = ua = u1
    pb = ub = np.uint64(0)
    for i in range(1, hp - 1):
        phr = phi_pad[i]
        phd = phi_pad[i + 1]
        phu = phi_pad[i - 1]
        fu, fr, fd = fr, fd, fu
        vd = valid_pad[i + 1]
        # fd held row i - 2, whole: rewritten where row i + 1 or row i - 2 has valid pixels
        ca = wp
        cb = -1
        if lo[i + 1] <= hi[i + 1]:
            ca = lo[i + 1]
            cb = hi[i + 1]
        if i >= 2 and lo[i - 2] <= hi[i - 2]:
            ca = min(ca, lo[i - 2])
            cb = max(cb, hi[i - 2])
        for j in range(np.uint64(max(ca, 0)), np.uint64(max(min(cb, wp - 1) + 1, 0))):
            fd[j] = np.float32(vd[j])
        # columns [a, b] hold every usable pixel of rows i - 1 .. i + 1; outside, the buffers of
        # this row are zero (usable and cut flags) or multiplied by zero validity
        # (unsigned column indices: numba then needs no negative-index checks and vectorizes)
        ja = np.uint64(max(1, min(lo[i - 1], min(lo[i], lo[i + 1])) - 1))
        jb = np.uint64(max(0, min(wp - 2, max(hi[i - 1], max(hi[i], hi[i + 1])) + 1)))
        for j in range(ua, ub + u1):  # these buffers held row i - 2 (written in its columns)
            us_cur[j] = zero
            bh_cur[j] = 0
            bv_cur[j] = 0
        # wrapped steps along the row, down, and down the two diagonals
        for j in range(ja - u1, jb + u1):
            p0 = phr[j]
            wh[j] = _wr(phr[j + u1] - p0)
            w1_cur[j] = _wr(phd[j + u1] - p0)
        wv_cur[ja - u1] = _wr(phd[ja - u1] - phr[ja - u1])
        for j in range(ja, jb + u2):
            p0 = phr[j]
            wv_cur[j] = _wr(phd[j] - p0)
            w2_cur[j] = _wr(phd[j - u1] - p0)
        # reliability buckets of row i: second differences along the row, column and diagonals
        qr = qbin_pad[i]
        _fill_outside(qr, ja, jb + u1, inv)  # outside [ja, jb]: nothing usable
        n_tips = zero
        for j in range(ja, jb + u1):
            hh = wh[j] - wh[j - u1]
            vv = wv_cur[j] - wv_prev[j]
            d1 = w1_cur[j] - w1_prev[j - u1]
            d2 = w2_cur[j] - w2_prev[j + u1]
            oh = fr[j - u1] * fr[j + u1]
            ov = fu[j] * fd[j]
            o1 = fu[j - u1] * fd[j + u1]
            o2 = fu[j + u1] * fd[j - u1]
            n_ok = oh + ov + o1 + o2
            s = hh * hh * oh + vv * vv * ov + d1 * d1 * o1 + d2 * d2 * o2
            b = np.sqrt(s * sc2 / max(n_ok, one))
            b = max(b, np.float32(nb // 2)) if n_ok < np.float32(3.5) else b  # borders come last
            b = np.float32(nb - 1) if n_ok < half else b
            usable = (b < np.float32(nb)) and fr[j] != zero
            us = one if usable else zero
            us_cur[j] = us
            qr[j] = np.uint8(b if usable else np.float32(_INVALID))
            tip = us if n_ok < half else zero
            tips[j] = np.uint8(tip)
            n_tips += tip
        # a pixel without a usable neighbour on both sides in any direction (the tip of a spur at a
        # silhouette) has no centred second difference: check the one-sided ones, where it has two
        # usable pixels in a line (a mixed pixel of two surfaces there breaks the straight continuation);
        # they are few: found eight flags at a time
        for w in range(ja >> u3, ((jb >> u3) + u1) if n_tips > zero else ja >> u3):
            if tips64[w] == 0:
                continue
            for j in range(max(w << u3, ja), min((w << u3) + u8, jb + u1)):
                if tips[j] == 0:
                    continue
                worst = np.float32(-1.0)
                for di, dj in ((0, -1), (0, 1), (-1, 0), (1, 0)):
                    i1 = i + di
                    i2 = i + 2 * di
                    j1 = np.int64(j) + dj
                    j2 = np.int64(j) + 2 * dj
                    if i2 < 0 or i2 >= hp or j2 < 0 or j2 >= wp:
                        continue
                    if not (valid_pad[i1, j1] and valid_pad[i2, j2]):
                        continue
                    dd = _wr(phr[j] - phi_pad[i1, j1]) - _wr(phi_pad[i1, j1] - phi_pad[i2, j2])
                    worst = max(worst, abs(dd))
                if worst >= zero and worst * worst * sc2 >= np.float32(nb * nb):
                    us_cur[j] = zero
                    qr[j] = inv
        jb2 = min(jb, np.uint64(wp - 3))
        # horizontal edges of row i, in one loop (the tests' flags: jump, ordering, texture; with
        # the modulation, the noise-adaptive ordering test in ok_h first)
        if mod_ordering:
            for j in range(ja, jb2 + u1):
                ok_h[j] = one if abs(wh[j]) <= jump else zero
                b1 = max(mod_pad[i, j], np.float32(1e-3))
                b2 = max(mod_pad[i, j + u1], np.float32(1e-3))
                tol = max(omin, oc * np.sqrt(one / (b1 * b1) + one / (b2 * b2)))
                ok_h[j] = ok_h[j] if wh[j] * sgn >= -tol else zero
        ar = avg_pad[i]
        kr = kr_pad[i]
        _fill_outside(kr, ja, jb2 + u1, unrel)
        for j in range(ja, jb2 + u1):
            ok = one if abs(wh[j]) <= jump else zero
            ok = ok if (ordering == 0) | (wh[j] * sgn >= -omin) else zero
            ok = ok_h[j] if mod_ordering else ok
            tx = one if abs(ar[j + u1] - ar[j]) <= max(tex * max(ar[j], ar[j + u1]), tmin) else zero
            tx = tx if use_texture >= 2 else one
            both = us_cur[j] * us_cur[j + u1]
            d = phr[j + u1] - phr[j]
            st = np.int8(-1) if d > PI else (np.int8(1) if d < -PI else np.int8(0))
            good = both * ok * tx > half
            kr[j] = st if good else np.int8(_UNREL)
            code = _PHASE_CUT if ok < half else _TEXTURE_CUT
            bh_cur[j] = code if (both > half and not good) else np.uint8(0)
        # vertical edges between rows i - 1 and i, in one loop: jump and texture tests, and a pixel
        # of a thin dark line along the rows (a valley) cuts both its vertical edges
        au = avg_pad[i - 1]
        ad = avg_pad[i + 1]
        kd = kd_pad[i - 1]
        _fill_outside(kd, ja, jb + u1, unrel)
        for j in range(ja, jb + u1):
            ok = one if abs(wv_prev[j]) <= jump else zero
            a = ar[j]
            a_u = au[j]
            a_d = ad[j]
            step = one if abs(a - a_u) <= max(tex * max(a, a_u), tmin) else zero
            v = _valley(a_u, a, a_d, tex, tmin)
            v = v if use_valleys else zero
            vv_cur[j] = v
            tx = step * (one - max(vv_prev[j], v))  # (vv_prev is zero without valleys)
            tx = tx if use_texture >= 1 else one
            both = us_prev[j] * us_cur[j]
            d = phr[j] - phu[j]
            st = np.int8(-1) if d > PI else (np.int8(1) if d < -PI else np.int8(0))
            good = both * ok * tx > half
            kd[j] = st if good else np.int8(_UNREL)
            code = _PHASE_CUT if ok < half else _TEXTURE_CUT
            bv_cur[j] = code if (both > half and not good) else np.uint8(0)
        # the cut flags of row i - 1 are complete now
        cu = cut_pad[i - 1]
        any_cut = np.uint8(0)
        ca_ = max(min(pa, ja), u1)  # the flags are zero outside the columns of rows i - 1 and i
        cb_ = min(max(pb, jb) + u1, np.uint64(wp - 2))
        _fill_outside(cu, ca_, cb_ + u1, np.uint8(0))
        for j in range(ca_, cb_ + u1):
            c = bh_prev[j] | bh_prev[j - u1] | bv_prev[j] | bv_cur[j]
            cu[j] = c
            any_cut |= c
        row_cut[i - 1] = any_cut
        ua = pa
        ub = pb
        pa = ja
        pb = jb
        wv_prev, wv_cur = wv_cur, wv_prev
        w1_prev, w1_cur = w1_cur, w1_prev
        w2_prev, w2_cur = w2_cur, w2_prev
        us_prev, us_cur = us_cur, us_prev
        vv_prev, vv_cur = vv_cur, vv_prev
        bh_prev, bh_cur = bh_cur, bh_prev
        bv_prev, bv_cur = bv_cur, bv_prev
    qbin_pad[0].fill(inv)
    qbin_pad[hp - 1].fill(inv)
    kr_pad[0].fill(unrel)
    kr_pad[hp - 1].fill(unrel)
    kd_pad[hp - 2].fill(unrel)
    kd_pad[hp - 1].fill(unrel)
    cu = cut_pad[hp - 2]
    any_cut = np.uint8(0)
    for j in range(1, wp - 1):
        c = bh_prev[j] | bh_prev[j - 1] | bv_prev[j]
        cu[j] = c
        any_cut |= c
    row_cut[hp - 2] = any_cut
    cut_pad[hp - 1].fill(0)
    row_cut[hp - 1] = 0
    for i in range(hp):
        cut_pad[i, 0] = 0
        cut_pad[i, wp - 1] = 0
    i0 = hp
    i1 = -1
    j0 = wp
    j1 = -1
    for i in range(hp):
        if lo[i] <= hi[i]:
            i0 = min(i0, i)
            i1 = i
            j0 = min(j0, lo[i])
            j1 = max(j1, hi[i])
    return i0, i1, j0, j1
