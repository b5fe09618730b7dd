"""Stage 1 of the unwrapping: the reliability of each pixel and the edges between neighbours.

One pass over the rows gives each usable pixel its reliability bucket (``qbin``), each edge to
the right and below its fringe-order step (``kr``, ``kd``; ``_UNREL`` where unreliable) and the
cut flags of the pixels of unreliable edges (see :mod:`rig.decode.unwrap`).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from rig.decode._kernels import PI, TWO_PI
from rig.decode.unwrap._codes import _INVALID, _PHASE_CUT, _TEXTURE_CUT, _UNREL, N_BINS

# constants of the row loops (numba freezes them; the unsigned ones keep column indices unsigned)
_ONE = np.float32(1.0)
_ZERO = np.float32(0.0)
_HALF = np.float32(0.5)
_U1 = np.uint64(1)
_U2 = np.uint64(2)
_U3 = np.uint64(3)
_U8 = np.uint64(8)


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



class EdgeInputs(NamedTuple):
    """The padded (H+2, W+2) inputs of :func:`_edges_kernel` (1-pixel border of unusable pixels).

    The kernel takes this, :class:`EdgeTests` and :class:`EdgeMaps` as plain tuples
    (``tuple(EdgeInputs(...))``, unpacked in field order): numba types a plain tuple in C, a named
    one in Python, which costs microseconds a call."""

    phi_pad: np.ndarray  # float32, wrapped phase, rad
    valid_pad: np.ndarray  # uint8, non-zero where the fringes are usable
    avg_pad: np.ndarray  # float32, average intensity A, DN (any float32 array without the texture test)
    mod_pad: np.ndarray  # float32, modulation B, DN (any float32 array when use_mod is False)


class EdgeTests(NamedTuple):
    """The thresholds of :func:`_edges_kernel` (from :class:`~rig.decode.unwrap.UnwrapSettings`)."""

    use_texture: int  # 0: no texture test, 1: on vertical edges only, 2: on all edges
    valleys: bool  # (with the texture test) one-pixel dark lines along the rows cut their vertical edges
    use_mod: bool  # the ordering tolerance adapts to the modulation B of both pixels
    ordering: int  # +1 / -1: the sign of the phase's steps along the rows; 0: no ordering test
    ordering_c: float  # rad DN: 4 sigma of the step noise is ordering_c * sqrt(1 / B1^2 + 1 / B2^2)
    ordering_min: float  # rad, the least tolerance of the ordering test
    scale: float  # reliability buckets per rad of the reliability measure D
    max_jump: float  # rad, the largest wrapped step an edge crosses
    texture_step: float  # relative step of A that cuts an edge
    texture_min: float  # DN, the least step of A that cuts


class EdgeMaps(NamedTuple):
    """The outputs of :func:`_edges_kernel`."""

    qbin_pad: np.ndarray  # (H+2, W+2) uint8, reliability bucket (0 most reliable; _INVALID: not unwrapped)
    kr_pad: np.ndarray  # (H+2, W+2) int8, fringe-order step to the right neighbour (_UNREL: unreliable edge)
    kd_pad: np.ndarray  # (H+2, W+2) int8, the same to the neighbour below
    cut_pad: np.ndarray  # (H+2, W+2) uint8, cut flags (_PHASE_CUT | _TEXTURE_CUT) of each pixel
    row_cut: np.ndarray  # (H+2,) uint8, the cut flags of each row or-ed together


class _Limits(NamedTuple):
    """The :class:`EdgeTests` as the row loops use them: thresholds in float32, flags combined."""

    use_texture: int
    use_valleys: bool  # valleys, with the texture test
    mod_ordering: bool  # the noise-adaptive ordering test (ordering and use_mod)
    ordering: int
    sign: np.float32  # float32(ordering)
    jump: np.float32
    texture_step: np.float32
    texture_min: np.float32
    ordering_c: np.float32
    ordering_min: np.float32
    bucket_scale2: np.float32  # (2 scale)^2: the squared reliability measure to squared buckets


@numba.njit(inline="always", cache=True)
def _limits(tests):
    """:class:`_Limits` of the :class:`EdgeTests` fields ``tests``."""
    use_texture, valleys, use_mod, ordering, ordering_c, ordering_min, scale, max_jump, texture_step, texture_min = \
        tests
    return _Limits(use_texture, valleys and use_texture >= 1, ordering != 0 and use_mod, ordering,
                   np.float32(ordering), np.float32(max_jump), np.float32(texture_step), np.float32(texture_min),
                   np.float32(ordering_c), np.float32(ordering_min), np.float32(scale * scale * 4.0))


@numba.njit(inline="always", cache=True)
def _copy_validity(vd, below, start, stop):
    """Row i + 1's validity ``vd`` into ``below`` (the ring slot that held row i - 2) over the
    columns [start, stop] where either row has usable pixels (elsewhere both are zero)."""
    for j in range(start, stop):
        below[j] = np.float32(vd[j])


@numba.njit(inline="always", cache=True)
def _clear_columns(usable, cut_h, cut_v, i, start, stop):
    """Zero row i's usable and cut flags in columns [start, stop] (where row i - 2 wrote them)."""
    us = usable[i & 1]
    bh = cut_h[i & 1]
    bv = cut_v[i & 1]
    for j in range(start, stop + np.uint64(1)):
        us[j] = np.float32(0.0)
        bh[j] = 0
        bv[j] = 0


@numba.njit(inline="always", fastmath=True, cache=True)
def _wrapped_steps(phi_pad, i, ja, jb, step_h, step_v, step_d1, step_d2):
    """Row i's wrapped phase steps to the right and down the column and both diagonals, over
    the columns ja - 1 .. jb + 1 that the second differences of [ja, jb] read."""
    phr = phi_pad[i]
    phd = phi_pad[i + 1]
    wh = step_h
    wv = step_v[i & 1]
    w1 = step_d1[i & 1]
    w2 = step_d2[i & 1]
    for j in range(ja - _U1, jb + _U1):
        p0 = phr[j]
        wh[j] = _wr(phr[j + _U1] - p0)
        w1[j] = _wr(phd[j + _U1] - p0)
    wv[ja - _U1] = _wr(phd[ja - _U1] - phr[ja - _U1])
    for j in range(ja, jb + _U2):
        p0 = phr[j]
        wv[j] = _wr(phd[j] - p0)
        w2[j] = _wr(phd[j - _U1] - p0)


@numba.njit(inline="always", fastmath=True, cache=True)
def _reliability(qr, i, ja, jb, lim, step_h, step_v, step_d1, step_d2, valid, usable, tips):
    """Row i's reliability buckets ``qr`` (outside [ja, jb]: _INVALID) from the second differences
    along the row, the column and both diagonals (those with both neighbours usable), and its
    usable flags; pixels with no such pair are spur tips (``tips``). Returns their number
    (float32)."""
    sc2 = lim.bucket_scale2
    wh = step_h
    wv_cur = step_v[i & 1]
    wv_prev = step_v[(i + 1) & 1]
    w1_cur = step_d1[i & 1]
    w1_prev = step_d1[(i + 1) & 1]
    w2_cur = step_d2[i & 1]
    w2_prev = step_d2[(i + 1) & 1]
    fu = valid[(i - 1) % 3]
    fr = valid[i % 3]
    fd = valid[(i + 1) % 3]
    us_cur = usable[i & 1]
    _fill_outside(qr, ja, jb + _U1, np.uint8(_INVALID))  # outside [ja, jb]: nothing usable
    n_tips = _ZERO
    for j in range(ja, jb + _U1):
        hh = wh[j] - wh[j - _U1]
        vv = wv_cur[j] - wv_prev[j]
        d1 = w1_cur[j] - w1_prev[j - _U1]
        d2 = w2_cur[j] - w2_prev[j + _U1]
        oh = fr[j - _U1] * fr[j + _U1]
        ov = fu[j] * fd[j]
        o1 = fu[j - _U1] * fd[j + _U1]
        o2 = fu[j + _U1] * fd[j - _U1]
        n_ok = oh + ov + o1 + o2
        s = hh * hh * oh + vv * vv * ov + d1 * d1 * o1 + d2 * d2 * o2
        b = np.sqrt(s * sc2 / max(n_ok, _ONE))
        b = max(b, np.float32(N_BINS // 2)) if n_ok < np.float32(3.5) else b  # borders come last
        b = np.float32(N_BINS - 1) if n_ok < _HALF else b
        usable = (b < np.float32(N_BINS)) and fr[j] != _ZERO
        us = _ONE if usable else _ZERO
        us_cur[j] = us
        qr[j] = np.uint8(b if usable else np.float32(_INVALID))
        tip = us if n_ok < _HALF else _ZERO
        tips[j] = np.uint8(tip)
        n_tips += tip
    return n_tips


@numba.njit(inline="always", fastmath=True, cache=True)
def _one_sided_curvature(phi_pad, valid_pad, i, j):
    """The largest one-sided second difference |wrap(phi_p - phi_1) - wrap(phi_1 - phi_2)| of pixel
    (i, j) over the four directions with two usable pixels 1, 2 in a line from it; -1 when none."""
    hp, wp = phi_pad.shape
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
        dd = _wr(phi_pad[i, j] - phi_pad[i1, j1]) - _wr(phi_pad[i1, j1] - phi_pad[i2, j2])
        worst = max(worst, abs(dd))
    return worst


@numba.njit(inline="always", fastmath=True, cache=True)
def _check_tips(phi_pad, valid_pad, qr, i, ja, jb, n_tips, lim, usable, tips, tips64):
    """A spur tip (a pixel without a usable neighbour on both sides in any direction, at a
    silhouette) has no centred second difference: the one-sided ones decide, where it has two usable
    pixels in a line (a mixed pixel of two surfaces there breaks the straight continuation). The
    tips are few: found eight flags at a time."""
    sc2 = lim.bucket_scale2
    us_cur = usable[i & 1]
    for w in range(ja >> _U3, ((jb >> _U3) + _U1) if n_tips > _ZERO else ja >> _U3):
        if tips64[w] == 0:
            continue
        for j in range(max(w << _U3, ja), min((w << _U3) + _U8, jb + _U1)):
            if tips[j] == 0:
                continue
            worst = _one_sided_curvature(phi_pad, valid_pad, i, j)
            if worst >= _ZERO and worst * worst * sc2 >= np.float32(N_BINS * N_BINS):
                us_cur[j] = _ZERO
                qr[j] = np.uint8(_INVALID)


@numba.njit(inline="always", fastmath=True, cache=True)
def _ordering_tolerance(mod_row, ja, jb2, lim, step_h, ok_h):
    """The jump and noise-adaptive ordering tests of row i's edges to the right (columns ja..jb2)
    into ``ok_h``, from the modulation ``B`` of both pixels (``mod_row``, DN)."""
    jump, oc, omin, sgn = lim.jump, lim.ordering_c, lim.ordering_min, lim.sign
    wh = step_h
    for j in range(ja, jb2 + _U1):
        ok_h[j] = _ONE if abs(wh[j]) <= jump else _ZERO
        b1 = max(mod_row[j], np.float32(1e-3))
        b2 = max(mod_row[j + _U1], np.float32(1e-3))
        tol = max(omin, oc * np.sqrt(_ONE / (b1 * b1) + _ONE / (b2 * b2)))
        ok_h[j] = ok_h[j] if wh[j] * sgn >= -tol else _ZERO


@numba.njit(inline="always", fastmath=True, cache=True)
def _horizontal_edges(phi_pad, avg_pad, kr, i, ja, jb, lim, step_h, usable, cut_h, ok_h):
    """Row i's edges to the right: order steps ``kr`` (_UNREL where unreliable or outside the
    columns) and the cut flags, from the jump, ordering and (``use_texture`` 2) texture tests;
    with the modulation, ``ok_h`` holds the noise-adaptive ordering test (:func:`_ordering_tolerance`)."""
    phr = phi_pad[i]
    ar = avg_pad[i]
    wp = phr.size
    jump, tex, tmin, omin, sgn = lim.jump, lim.texture_step, lim.texture_min, lim.ordering_min, lim.sign
    wh = step_h
    us_cur = usable[i & 1]
    bh_cur = cut_h[i & 1]
    jb2 = min(jb, np.uint64(wp - 3))
    _fill_outside(kr, ja, jb2 + _U1, np.int8(_UNREL))
    for j in range(ja, jb2 + _U1):
        ok = _ONE if abs(wh[j]) <= jump else _ZERO
        ok = ok if (lim.ordering == 0) | (wh[j] * sgn >= -omin) else _ZERO
        ok = ok_h[j] if lim.mod_ordering else ok
        tx = _ONE if abs(ar[j + _U1] - ar[j]) <= max(tex * max(ar[j], ar[j + _U1]), tmin) else _ZERO
        tx = tx if lim.use_texture >= 2 else _ONE
        both = us_cur[j] * us_cur[j + _U1]
        d = phr[j + _U1] - phr[j]
        st = np.int8(-1) if d > PI else (np.int8(1) if d < -PI else np.int8(0))
        good = both * ok * tx > _HALF
        kr[j] = st if good else np.int8(_UNREL)
        code = _PHASE_CUT if ok < _HALF else _TEXTURE_CUT
        bh_cur[j] = code if (both > _HALF and not good) else np.uint8(0)


@numba.njit(inline="always", fastmath=True, cache=True)
def _vertical_edges(phi_pad, avg_pad, kd, i, ja, jb, lim, step_v, usable, valley, cut_v):
    """The edges between rows i - 1 and i: order steps ``kd`` (row i - 1's, _UNREL where
    unreliable or outside the columns) and the cut flags, from the jump and texture tests; a
    pixel of a one-pixel dark line along the rows (a valley) cuts both its vertical edges."""
    phr = phi_pad[i]
    phu = phi_pad[i - 1]
    ar = avg_pad[i]
    au = avg_pad[i - 1]
    ad = avg_pad[i + 1]
    jump, tex, tmin = lim.jump, lim.texture_step, lim.texture_min
    wv_prev = step_v[(i + 1) & 1]
    vv_cur = valley[i & 1]
    vv_prev = valley[(i + 1) & 1]
    us_cur = usable[i & 1]
    us_prev = usable[(i + 1) & 1]
    bv_cur = cut_v[i & 1]
    _fill_outside(kd, ja, jb + _U1, np.int8(_UNREL))
    for j in range(ja, jb + _U1):
        ok = _ONE if abs(wv_prev[j]) <= jump else _ZERO
        a = ar[j]
        a_u = au[j]
        a_d = ad[j]
        step = _ONE if abs(a - a_u) <= max(tex * max(a, a_u), tmin) else _ZERO
        v = _valley(a_u, a, a_d, tex, tmin)
        v = v if lim.use_valleys else _ZERO
        vv_cur[j] = v
        tx = step * (_ONE - max(vv_prev[j], v))  # (vv_prev is zero without valleys)
        tx = tx if lim.use_texture >= 1 else _ONE
        both = us_prev[j] * us_cur[j]
        d = phr[j] - phu[j]
        st = np.int8(-1) if d > PI else (np.int8(1) if d < -PI else np.int8(0))
        good = both * ok * tx > _HALF
        kd[j] = st if good else np.int8(_UNREL)
        code = _PHASE_CUT if ok < _HALF else _TEXTURE_CUT
        bv_cur[j] = code if (both > _HALF and not good) else np.uint8(0)


@numba.njit(inline="always", cache=True)
def _cut_flags(cu, i, start, stop, cut_h, cut_v):
    """Row i - 1's cut flags ``cu`` (complete once row i's vertical edges are known): a pixel of
    a cut edge is cut. Zero outside columns [start, stop]; returns the flags or-ed together."""
    bh_prev = cut_h[(i + 1) & 1]
    bv_prev = cut_v[(i + 1) & 1]
    bv_cur = cut_v[i & 1]
    any_cut = np.uint8(0)
    _fill_outside(cu, start, stop + _U1, np.uint8(0))
    for j in range(start, stop + _U1):
        c = bh_prev[j] | bh_prev[j - _U1] | bv_prev[j] | bv_cur[j]
        cu[j] = c
        any_cut |= c
    return any_cut


@numba.njit(inline="always", cache=True)
def _border_rows(qbin_pad, kr_pad, kd_pad, cut_pad, row_cut, cut_h, cut_v):
    """What the row loop leaves: the border rows (nothing usable, no reliable edge) and the cut
    flags of row hp - 2 (the last one the loop went through)."""
    hp, wp = qbin_pad.shape
    inv = np.uint8(_INVALID)
    unrel = np.int8(_UNREL)
    bh_prev = cut_h[(hp - 2) & 1]
    bv_prev = cut_v[(hp - 2) & 1]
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


@numba.njit(inline="always", cache=True)
def _spans_box(lo, hi, wp):
    """The box of the row spans: rows i0..i1, columns j0..j1 (i1 < i0, j0 = wp: no span)."""
    hp = lo.size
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


@numba.njit(fastmath=True, cache=True, nogil=True)
def _edges_kernel(inputs, tests, maps, lo, hi):
    """Stage 1 in one pass of branch-free row loops over the span of usable pixels of each row
    (``lo``, ``hi`` from :func:`_row_spans`): the :class:`EdgeMaps` ``maps`` from the
    :class:`EdgeInputs` ``inputs`` and the :class:`EdgeTests` ``tests`` (the three as plain tuples,
    see :class:`EdgeInputs`). qbin / kr / kd are written
    whole (_INVALID / _UNREL outside the spans), and so is cut_pad (0 outside the usable pixels).
    Returns the box of the spans, rows i0..i1 and columns j0..j1 (i1 < i0: none).

    The row helpers take arrays, not the tuples, and use each on every path (the noise-adaptive
    test is a helper of its own, called on its branch): an array that an inlined helper takes
    from a tuple, or uses on one branch only, keeps reference counts that numba can't prune, paid
    row after row."""
    phi_pad, valid_pad, avg_pad, mod_pad = inputs
    qbin_pad, kr_pad, kd_pad, cut_pad, row_cut = maps
    hp, wp = phi_pad.shape
    # scratch of the row loop, (wp,) a row; what several rows need is a ring indexed by the row
    # number: row k in slot k & 1 (k % 3 for the validity)
    valid = np.zeros((3, wp), np.float32)  # 1.0 where usable, rows i - 1, i, i + 1
    for j in range(wp):
        valid[0, j] = np.float32(valid_pad[0, j])
        valid[1, j] = np.float32(valid_pad[1, j])
    step_h = np.zeros(wp, np.float32)  # wrapped phase step to the right neighbour, row i
    step_v = np.zeros((2, wp), np.float32)  # ... to the neighbour below, rows i and i - 1
    step_d1 = np.zeros((2, wp), np.float32)  # ... below right
    step_d2 = np.zeros((2, wp), np.float32)  # ... below left
    usable = np.zeros((2, wp), np.float32)  # 1.0 where unwrapped (reliable enough)
    valley = np.zeros((2, wp), np.float32)  # 1.0 on a one-pixel dark line along the rows
    cut_h = np.zeros((2, wp), np.uint8)  # cut flag of the edge to the right
    cut_v = np.zeros((2, wp), np.uint8)  # cut flag of the edge above
    tips = np.zeros((wp + 7) // 8 * 8, np.uint8)  # spur tips of row i (see _check_tips)
    tips64 = tips.view(np.uint64)  # (read eight at a time)
    ok_h = np.zeros(wp, np.float32)  # the noise-adaptive ordering test of row i's edges to the right
    lim = _limits(tests)
    # the columns [ja, jb] (below) of the last two rows: the usable and cut flags are zero outside them
    pa = ua = _U1
    pb = ub = np.uint64(0)
    for i in range(1, hp - 1):
        # row i + 1's validity where row i + 1 or row i - 2 (the slot's last row) has usable pixels
        ca = wp
        cb = -1
        if lo[i + 1] <= hi[i + 1]:
            ca = lo[i + 1]
            cb = hi[i + 1]
        if i >= 2 and lo[i - 2] <= hi[i - 2]:
            ca = min(ca, lo[i - 2])
            cb = max(cb, hi[i - 2])
        _copy_validity(valid_pad[i + 1], valid[(i + 1) % 3], np.uint64(max(ca, 0)),
                       np.uint64(max(min(cb, wp - 1) + 1, 0)))
        # columns [ja, jb] hold every usable pixel of rows i - 1 .. i + 1; outside, the buffers of
        # this row are zero (usable and cut flags) or multiplied by zero validity
        # (unsigned column indices: numba then needs no negative-index checks and vectorizes)
        ja = np.uint64(max(1, min(lo[i - 1], min(lo[i], lo[i + 1])) - 1))
        jb = np.uint64(max(0, min(wp - 2, max(hi[i - 1], max(hi[i], hi[i + 1])) + 1)))
        _clear_columns(usable, cut_h, cut_v, i, ua, ub)
        _wrapped_steps(phi_pad, i, ja, jb, step_h, step_v, step_d1, step_d2)
        qr = qbin_pad[i]
        n_tips = _reliability(qr, i, ja, jb, lim, step_h, step_v, step_d1, step_d2, valid, usable, tips)
        _check_tips(phi_pad, valid_pad, qr, i, ja, jb, n_tips, lim, usable, tips, tips64)
        if lim.mod_ordering:
            _ordering_tolerance(mod_pad[i], ja, min(jb, np.uint64(wp - 3)), lim, step_h, ok_h)
        _horizontal_edges(phi_pad, avg_pad, kr_pad[i], i, ja, jb, lim, step_h, usable, cut_h, ok_h)
        _vertical_edges(phi_pad, avg_pad, kd_pad[i - 1], i, ja, jb, lim, step_v, usable, valley, cut_v)
        # (the cut flags are zero outside the columns of rows i - 1 and i)
        row_cut[i - 1] = _cut_flags(cut_pad[i - 1], i, max(min(pa, ja), _U1), min(max(pb, jb) + _U1, np.uint64(wp - 2)),
                                    cut_h, cut_v)
        ua = pa
        ub = pb
        pa = ja
        pb = jb
    _border_rows(qbin_pad, kr_pad, kd_pad, cut_pad, row_cut, cut_h, cut_v)
    return _spans_box(lo, hi, wp)
