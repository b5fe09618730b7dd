"""Spatial phase unwrapping that refuses doubtful pixels rather than guessing.

The wrapped phase ``phi`` is unwrapped into ``phi + 2 pi n`` with an integer
fringe order ``n`` per pixel, in three stages of one or two passes each:

1. **Reliability and edges.** Each usable pixel gets a reliability measure
   from the wrapped second differences along the row, the column and both
   diagonals (Herraez et al., Applied Optics 41, 2002),
   ``D = sqrt(H^2 + V^2 + D1^2 + D2^2)`` with
   ``H = wrap(phi[i, j+1] - phi[i, j]) - wrap(phi[i, j] - phi[i, j-1])``: it
   grows with noise (low modulation) and with phase curvature (discontinuities,
   the steep sides of the nose, aliased fringes). Pixels with
   ``D > max_curvature`` are not unwrapped. The edge between two 4-neighbours
   is *reliable* when

   * its wrapped step is at most ``max_jump``: a step near pi is as likely
     ``d`` as ``d -+ 2 pi``;
   * (``ordering``) along image rows it does not step against the order of
     the projector coordinate: on any surface that both devices see, the
     projector coordinate is monotonic along the epipolar lines (the rows, for a
     horizontal baseline), so a step the wrong way is a mixed pixel or an
     occlusion, where the true jump is unknown;
   * (``average`` given) the average intensity changes by less than
     ``texture_step`` (and ``texture_min_dn``): a depth discontinuity whose
     phase jump happens to be a whole number of fringes is invisible in the
     phase, but the two surfaces are shaded differently (the jaw line over the
     neck, a bust's silhouette against the wall). This test also cuts at albedo
     edges and folds (irises, nostrils, the mouth), which costs coverage there.
     (``texture_valleys``) A pixel darker than both its neighbours above and
     below by together more than the texture step cuts its vertical edges: a
     slanted jaw line can show as a one-pixel dark line (grazing, mixed
     pixels) whose two steps each pass the step test.

   The two pixels of an unreliable edge are *cut* pixels: phase cuts (jump,
   ordering) sit on a discontinuity, texture cuts on a shading step.
2. **Core regions.** Usable pixels farther than ``cut_margin`` (Manhattan
   distance) from every cut pixel are joined, in one raster pass, into
   regions by a union-find that carries the fringe-order offsets between
   provisional labels. A pixel whose upper and left neighbours imply
   different orders (a residue of the phase field) is rejected. The margin
   closes short gaps in the cut lines along a discontinuity, so that a few
   reliable-looking edges across a silhouette don't bridge two surfaces.
3. **Growth.** The pixels left out (near cuts, rejected) are added in order
   of reliability (a bucket queue), at most ``max_growth`` steps from a core
   region, each accepted only when all its unwrapped neighbours across
   reliable edges agree on its region and order. Regions are never merged:
   two regions that touch after the growth meet across a discontinuity or
   through a gap in one, and the relation of their orders would be a guess.
   Where they touch, the contact pixels and the grown pixels within
   ``cut_margin + 1`` of the contact are dropped; so are the pixels within
   ``cut_drop_radius`` of a phase cut (at a real silhouette they see both
   surfaces). Regions smaller than ``min_component`` are dropped.

Every reliable edge inside a component is consistent by construction. The
fringe orders of a component are relative to an arbitrary start: each
component is anchored separately (by the marker). What this cannot see: a
discontinuity whose jump is a whole number of fringes, with the same shading
on both sides, along a line without any other cut (the unwrapping then joins
the two surfaces with a wrong relative order); the tests show where the
safeguards above close that gap on the simulated face and on real data.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import cv2
import numba
import numpy as np

from rig.decode._kernels import PI, TWO_PI
from rig.decode._workspace import Workspace
from rig.decode.errors import DecodeError

__all__ = ["UnwrapResult", "UnwrapSettings", "unwrap_phase", "infer_ordering", "N_BINS"]

#: Number of reliability buckets of the growth queue.
N_BINS = 64
_INVALID = 255
_UNREL = 100  # kr / kd code of an unreliable edge
_PHASE_CUT = np.uint8(1)  # cut flag bits: the phase itself is discontinuous (jump, ordering)
_TEXTURE_CUT = np.uint8(2)  # only the shading steps


class UnwrapSettings(NamedTuple):
    """Thresholds of :func:`unwrap_phase`.

    Attributes
    ----------
    max_jump : float, rad; largest wrapped-phase step between neighbours that is crossed
    max_curvature : float, rad; pixels with a larger reliability measure ``D`` are not unwrapped
    ordering_min_step : float, rad; tolerance of the ordering test (a step against the order
        by more than this is unreliable)
    ordering_noise_dn : float, DN; with ``modulation`` given, the tolerance is at least 4 sigma
        of the step noise ``sqrt(2/3) noise / B`` of both pixels
    texture_step : float; relative change ``|A1 - A2| / max(A1, A2)`` that cuts an edge (with ``average``)
    texture_min_dn : float, DN; smallest step of ``A`` that cuts (noise in dark regions stays below it)
    texture_vertical_only : bool; apply the texture test to vertical edges only (where the ordering
        test can't help: a discontinuity along the rows, such as the jaw line), so that albedo
        features (eyes, lips) stay connected through their sides
    cut_margin : int, pixels; core pixels keep at least this Manhattan distance from cut pixels
    max_growth : int, pixels; the growth stage adds pixels at most this many steps from a core
    min_component : int, pixels; smaller components are dropped
    cut_drop_radius : int, pixels; pixels within this Manhattan distance of a cut pixel are left out
        (at a silhouette they see both surfaces); -1 keeps them all
    erode_open_borders : bool; leave out the pixels of a component next to a usable pixel that is
        not in it (where a region stops without a visible reason)
    texture_valleys : bool; (with the texture test) a pixel darker than both its neighbours above and
        below by together more than the texture step cuts its two vertical edges: a one-pixel dark
        line along the rows (a grazing or mixed pixel on an occluding contour such as a slanted jaw
        line) splits the shading step of the silhouette into two smaller steps that each pass the
        step test. Only along the columns, where the ordering test can't see a discontinuity:
        across the rows it does, and thin albedo lines there (lid, nostril folds) stay connected
    """

    max_jump: float = 2.0
    max_curvature: float = 1.2
    ordering_min_step: float = 0.1
    ordering_noise_dn: float = 2.0
    texture_step: float = 0.12
    texture_min_dn: float = 4.0
    texture_vertical_only: bool = False
    cut_margin: int = 3
    max_growth: int = 4
    min_component: int = 200
    cut_drop_radius: int = 2
    erode_open_borders: bool = True
    texture_valleys: bool = True


class UnwrapResult(NamedTuple):
    """Fringe orders and components of an unwrapped phase map.

    Attributes
    ----------
    fringe_order : (H, W) int32, the 2 pi multiple of each pixel, relative to its
        component; 0 where ``labels == 0``
    labels : (H, W) int32, component of each pixel, 1 for the largest, 2, ...;
        0 where not unwrapped
    component_sizes : (n_components + 1,) int64, pixels per label (index 0: 0)
    n_rejected : int, pixels rejected because their neighbours disagreed on their order or region
    n_dropped : int, pixels dropped: small components, and growth and contact pixels where
        two components touch
    """

    fringe_order: np.ndarray
    labels: np.ndarray
    component_sizes: np.ndarray
    n_rejected: int
    n_dropped: int

    def unwrapped_phase(self, wrapped_phase: np.ndarray) -> np.ndarray:
        """(H, W) float32, rad: ``wrapped + 2 pi * fringe_order``, NaN where not unwrapped."""
        out = np.asarray(wrapped_phase, np.float32) + np.float32(2 * np.pi) * self.fringe_order
        return np.where(self.labels > 0, out, np.float32(np.nan)).astype(np.float32)


# --------------------------------------------------------------------------- stage 1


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


# --------------------------------------------------------------------------- stage 2


@numba.njit(inline="always", cache=True)
def _find(parent, offs, x):
    """Root of label x and the order offset from x's frame to the root's (path compression)."""
    r = x
    tot = 0
    while parent[r] != r:
        tot += offs[r]
        r = parent[r]
    c = x
    acc = tot
    while c != r:
        nx = parent[c]
        oc = offs[c]
        parent[c] = r
        offs[c] = acc
        acc -= oc
        c = nx
    return r, tot


@numba.njit(cache=True, nogil=True)
def _core_regions(qbin_pad, near_pad, kr_pad, kd_pad, lab_pad, ord_pad, parent, offs, label_size, rest, lo, hi):
    """Raster union-find of the core pixels (usable, not near a cut).

    lab / ord get the provisional label and the order in its frame (lab: 0 for none, written in
    the row spans and one pixel around those of the rows above and below, the pixels that the
    unwrapping reads; ord: the labelled ones); parent / offs the label forest; label_size the
    pixels per label; rest the usable pixels left out.
    Returns (n_labels, n_rejected, n_rest)."""
    hp, wp = qbin_pad.shape
    qbin = qbin_pad.ravel()
    near = near_pad.ravel()
    kr = kr_pad.ravel()
    kd = kd_pad.ravel()
    lab = lab_pad.ravel()
    order = ord_pad.ravel()
    nl = 0
    n_rej = 0
    n_rest = 0
    one = np.uint64(1)
    uwp = np.uint64(wp)
    # the roots (and offsets) of the last pair of different labels met above and to the left: along
    # the border between two provisional labels the same pair comes pixel after pixel, and the roots
    # change only at a union
    pair_u = np.int32(-1)
    pair_l = np.int32(-1)
    ru = rl = du = dl = 0
    lab_pad[0].fill(0)
    lab_pad[hp - 1].fill(0)
    for i in range(1, hp - 1):
        row = np.uint64(i * wp)
        start = row + np.uint64(max(lo[i], 1))
        stop = max(row + np.uint64(max(min(hi[i], wp - 2) + 1, 1)), start)
        # no label outside the span, as far as it is read: one column beyond the spans of rows
        # i - 1 .. i + 1 (the neighbours of their usable pixels; farther, lab is not written)
        wa = min(lo[i - 1], min(lo[i], lo[i + 1])) - 1
        wb = max(hi[i - 1] if lo[i - 1] <= hi[i - 1] else -1,
                 max(hi[i] if lo[i] <= hi[i] else -1, hi[i + 1] if lo[i + 1] <= hi[i + 1] else -1)) + 1
        for p in range(row + np.uint64(min(max(wa, 0), wp)), start):
            lab[p] = 0
        for p in range(stop, row + np.uint64(min(max(wb + 1, 0), wp))):
            lab[p] = 0
        for p in range(start, stop):  # unsigned: no negative-index checks
            lab[p] = 0
            if qbin[p] == _INVALID:
                continue
            if near[p] != 0:
                rest[n_rest] = p
                n_rest += 1
                continue
            ll = lab[p - one]
            kl = kr[p - one]
            lu = lab[p - uwp]
            ku = kd[p - uwp]
            has_l = ll > 0 and kl != _UNREL
            has_u = lu > 0 and ku != _UNREL
            if has_l:
                op = order[p - one] + kl
                if has_u:
                    ou = order[p - uwp] + ku
                    if lu == ll:
                        if ou != op:
                            n_rej += 1
                            rest[n_rest] = p
                            n_rest += 1
                            continue
                    else:
                        if lu != pair_u or ll != pair_l:
                            ru, du = _find(parent, offs, lu)
                            rl, dl = _find(parent, offs, ll)
                            pair_u, pair_l = lu, ll
                        if ru == rl:
                            if ou + du != op + dl:
                                n_rej += 1
                                rest[n_rest] = p
                                n_rest += 1
                                continue
                        else:
                            parent[ru] = rl
                            offs[ru] = op + dl - ou - du
                            pair_u = -1  # the forest changed
                lab[p] = ll
                order[p] = op
                label_size[ll] += 1
            elif has_u:
                lab[p] = lu
                order[p] = order[p - uwp] + ku
                label_size[lu] += 1
            else:
                nl += 1
                parent[nl] = nl
                offs[nl] = 0
                label_size[nl] = 1
                lab[p] = nl
                order[p] = 0
    return nl, n_rej, n_rest


@numba.njit(cache=True, nogil=True)
def _flatten(parent, offs, n_labels, label_size, root_of, off_of, root_size):
    """Every provisional label's root and offset to it; pixels per root (root_size, n_labels + 1
    entries, zeroed here). root_of / off_of hold 2 (n_labels + 1) entries: label ``n_labels + 1 + r``
    (a pixel grown from root r) maps to r and 0."""
    root_size[:n_labels + 1] = 0
    root_of[0] = 0
    off_of[0] = 0
    for lbl in range(1, n_labels + 1):
        r, d = _find(parent, offs, lbl)
        root_of[lbl] = r
        off_of[lbl] = d
        root_size[r] += label_size[lbl]
    for lbl in range(n_labels + 1):
        root_of[n_labels + 1 + lbl] = lbl
        off_of[n_labels + 1 + lbl] = 0


@numba.njit(cache=True, nogil=True)
def _rank_components(root_size, root_of, min_component, comp_of, sizes):
    """Final components: the roots of at least ``min_component`` pixels, numbered 1, 2, ... by
    decreasing size (ties: the lower root first). ``comp_of`` gets every provisional label's
    component (0: dropped; labels ``root_of`` maps, the grown ones too), ``sizes[c]`` the pixels
    of component c (``sizes[0]`` 0).
    Returns (n_components, pixels of the dropped roots)."""
    n_roots = root_size.size
    keep = np.empty(n_roots, np.int64)
    n_keep = 0
    dropped = 0
    for r in range(n_roots):
        if root_size[r] >= min_component:
            keep[n_keep] = r
            n_keep += 1
        else:
            dropped += root_size[r]
    keep = keep[:n_keep]
    keep = keep[np.argsort(-root_size[keep], kind="mergesort")]  # stable
    comp_of_root = np.zeros(n_roots, np.int32)
    sizes[0] = 0
    for k in range(n_keep):
        comp_of_root[keep[k]] = k + 1
        sizes[k + 1] = root_size[keep[k]]
    for lbl in range(comp_of.size):
        comp_of[lbl] = comp_of_root[root_of[lbl]]
    comp_of[0] = 0
    return n_keep, dropped


# --------------------------------------------------------------------------- stage 3


@numba.njit(cache=True, nogil=True)
def _grow(qbin_pad, kr_pad, kd_pad, lab_pad, ord_pad, root_of, off_of, root_size, max_depth, rest, n_rest,
          grown_label, c_p, c_q, depth, queued, nxt):
    """Quality-guided, depth-limited growth of the core regions into the left-out pixels.

    Grown pixels get the label ``grown_label + root`` (their root's, told apart from the core
    pixels: ``root_of`` / ``off_of`` map it to the root and 0) and the order in the root's frame
    (lab = -1 marks a rejected pixel). Contacts between different roots are recorded as pixel pairs
    (c_p, c_q). depth / queued / nxt need no clearing: they are read only where written (the
    left-out pixels' queued flags first of all). The common cases run without branches (the
    outcomes are unpredictable); the rare ones (disagreeing neighbours, contacts) take a branch.
    Returns (n_rejected, n_contacts)."""
    hp, wp = qbin_pad.shape
    qbin = qbin_pad.ravel()
    kr = kr_pad.ravel()
    kd = kd_pad.ravel()
    lab = lab_pad.ravel()
    order = ord_pad.ravel()
    nb = N_BINS
    head = np.full(256, -1, np.int32)  # every uint8 bucket: the unusable one (255) is written, never used
    cur = nb
    cap = c_p.size
    m = 0
    unrel = np.int8(_UNREL)
    # unsigned pixel indices: numba then needs no negative-index checks
    u1 = np.uint64(1)
    uwp = np.uint64(wp)
    for t in range(n_rest):
        p = np.uint64(rest[t])
        adjacent = (((kr[p] != unrel) & (lab[p + u1] > 0)) | ((kr[p - u1] != unrel) & (lab[p - u1] > 0))
                    | ((kd[p] != unrel) & (lab[p + uwp] > 0)) | ((kd[p - uwp] != unrel) & (lab[p - uwp] > 0)))
        b = qbin[p]
        hb = head[b]
        nxt[p] = hb  # p is in no queue yet
        head[b] = np.int32(p) if adjacent else hb
        queued[p] = np.uint8(adjacent)
        cur = min(cur, np.int64(b)) if adjacent else cur
    n_rej = 0
    far = max_depth + 1
    while True:
        while cur < nb and head[cur] == -1:
            cur += 1
        if cur >= nb:
            break
        p = np.uint64(head[cur])
        head[cur] = nxt[p]
        queued[p] = 0
        # the unwrapped neighbours across reliable edges: right, left, below, above
        qa = p + u1
        qb = p - u1
        qc = p + uwp
        qd = p - uwp
        ka = kr[p]
        kb = kr[qb]
        kc = kd[p]
        kk = kd[qd]
        la = lab[qa]
        lb = lab[qb]
        lc = lab[qc]
        ld = lab[qd]
        va = (ka != unrel) & (la > 0)
        vb = (kb != unrel) & (lb > 0)
        vc = (kc != unrel) & (lc > 0)
        vd = (kk != unrel) & (ld > 0)
        ia = np.uint64(max(la, 0))
        ib = np.uint64(max(lb, 0))
        ic = np.uint64(max(lc, 0))
        id_ = np.uint64(max(ld, 0))
        ra = root_of[ia]
        rb = root_of[ib]
        rc = root_of[ic]
        rd = root_of[id_]
        oa = order[qa] + off_of[ia] - ka
        ob = order[qb] + off_of[ib] + kb
        oc = order[qc] + off_of[ic] - kc
        od = order[qd] + off_of[id_] + kk
        da = np.int64(depth[qa]) + 1  # loads outside the selects (they stay branch-free then)
        db = np.int64(depth[qb]) + 1
        dc = np.int64(depth[qc]) + 1
        dd = np.int64(depth[qd]) + 1
        da = da if la >= grown_label else 1  # core pixels: depth 0
        db = db if lb >= grown_label else 1
        dc = dc if lc >= grown_label else 1
        dd = dd if ld >= grown_label else 1
        da = da if va else far
        db = db if vb else far
        dc = dc if vc else far
        dd = dd if vd else far
        d0 = min(min(da, db), min(dc, dd))
        r0 = ra if va else (rb if vb else (rc if vc else (rd if vd else -1)))
        o0 = oa if va else (ob if vb else (oc if vc else od))
        differ = ((va & ((ra != r0) | (oa != o0))) | (vb & ((rb != r0) | (ob != o0)))
                  | (vc & ((rc != r0) | (oc != o0))) | (vd & ((rd != r0) | (od != o0))))
        if differ or r0 < 0:  # rejected; two regions meet through p where their roots differ
            n_rej += 1
            lab[p] = -1
            q0 = qa if va else (qb if vb else (qc if vc else qd))
            for t in range(4):
                if t == 0:
                    v, rq, q = va, ra, qa
                elif t == 1:
                    v, rq, q = vb, rb, qb
                elif t == 2:
                    v, rq, q = vc, rc, qc
                else:
                    v, rq, q = vd, rd, qd
                if v and rq != r0 and m < cap:
                    c_p[m] = np.int32(q0)
                    c_q[m] = np.int32(q)
                    m += 1
            continue
        if d0 > max_depth:
            continue  # too far from the core for now; a closer neighbour may queue it again
        lab[p] = grown_label + r0
        order[p] = o0
        depth[p] = d0
        root_size[r0] += 1
        for t in range(4):
            if t == 0:
                q = qa
                k = ka
            elif t == 1:
                q = qb
                k = kb
            elif t == 2:
                q = qc
                k = kc
            else:
                q = qd
                k = kk
            lq = lab[q]
            rq = root_of[np.uint64(max(lq, 0))]
            if min(lq, abs(rq - r0)) > 0 and m < cap:  # lq > 0 and rq != r0 in one test (rare)
                c_p[m] = np.int32(p)
                c_q[m] = np.int32(q)
                m += 1
            b = np.uint64(qbin[q])
            qq = queued[q]
            push = (lq == 0) & (k != unrel) & (qq == 0) & (b != _INVALID)
            hb = head[b]
            nq = nxt[q]
            nxt[q] = hb if push else nq
            head[b] = np.int32(q) if push else hb
            queued[q] = qq | np.uint8(push)
            cb = min(np.uint64(cur), b)
            cur = np.int64(cb) if push else cur
    return n_rej, m


@numba.njit(cache=True, nogil=True)
def _drop_at_contacts(lab_pad, n_labels, comp_of, c_p, c_q, n_contacts, radius, lo, hi):
    """Where two different final components touch: drop both contact pixels and the grown
    pixels (labels > ``n_labels``, see _grow) within ``radius`` (Manhattan) of them (in the row spans
    lo..hi: lab is not written far outside them). Returns the number of pixels dropped."""
    hp, wp = lab_pad.shape
    lab = lab_pad.ravel()
    dropped = 0
    for t in range(n_contacts):
        p = c_p[t]
        q = c_q[t]
        lp = lab[p]
        lq = lab[q]
        if lp <= 0 or lq <= 0:
            continue
        cp = comp_of[lp]
        cq = comp_of[lq]
        if cp == cq or cp == 0 or cq == 0:
            continue
        for c in (p, q):
            ci = c // wp
            cj = c - ci * wp
            for di in range(-radius, radius + 1):
                ii = ci + di
                if ii < 1 or ii >= hp - 1:
                    continue
                span = radius - abs(di)
                for dj in range(-span, span + 1):
                    jj = cj + dj
                    if jj < max(lo[ii], 1) or jj > min(hi[ii], wp - 2):
                        continue
                    x = ii * wp + jj
                    if lab[x] > 0 and (lab[x] > n_labels or x == p or x == q):
                        lab[x] = 0
                        dropped += 1
    return dropped


@numba.njit(cache=True, nogil=True)
def _dilate_cuts(cut_pad, row_cut, mask, radius, out, i0, i1, j0, j1, whole):
    """``out`` = 1 at the pixels within Manhattan distance ``radius`` (>= 0) of a cut pixel with a
    flag of ``mask`` (cut_pad & mask != 0), else 0, nothing from outside the image (as r passes of
    the 3x3 cross would make it), in the box of rows i0..i1 and columns j0..j1 (clipped to the image);
    ``whole``: every other pixel of out is set to 0, else left as it is. row_cut (hp,): the cut flags
    of each row or-ed together (rows without a flag of mask are skipped).

    Row by row: the horizontal dilations H_s (s = 0..radius) of the last 2 radius + 1 rows are kept
    in a ring, and output row i is the or of H_(radius - |d|) of rows i + d, |d| <= radius (the
    diamond is the union of these horizontal runs)."""
    hp, wp = cut_pad.shape
    rr = radius
    nr = 1  # ring slots: a power of two >= 2 radius + 1 (row k in slot k & (nr - 1))
    while nr < 2 * rr + 1:
        nr *= 2
    ring = np.zeros((nr, rr + 1, wp), np.uint8)
    used = np.zeros(nr, np.bool_)  # the slot's row has a flag of mask
    if whole:
        out.ravel().fill(0)
    i0 = max(i0, 0)
    i1 = min(i1, hp - 1)
    ja = np.uint64(max(j0, 0))
    jb = np.uint64(max(min(j1, wp - 1) + 1, 0))
    uw = np.uint64(wp)
    u1 = np.uint64(1)
    m8 = np.uint8(mask)
    n_used = 0
    for k in range(i0 - rr, i1 + rr + 1):
        slot = (k - i0 + rr) & (nr - 1)
        n_used -= np.int64(used[slot])
        used[slot] = 0 <= k < hp and (row_cut[max(min(k, hp - 1), 0)] & m8) != 0
        if used[slot]:
            n_used += 1
            h = ring[slot]
            src = cut_pad[k]
            h0 = h[0]
            for j in range(uw):  # unsigned indices: no negative-index checks, vectorized
                h0[j] = np.uint8(1) if (src[j] & m8) != 0 else np.uint8(0)
            for t in range(1, rr + 1):
                hq = h[t - 1]
                ht = h[t]
                ht[0] = hq[0] | hq[min(1, wp - 1)]
                for j in range(u1, uw - u1):
                    ht[j] = hq[j - u1] | hq[j] | hq[j + u1]
                ht[wp - 1] = hq[max(wp - 2, 0)] | hq[wp - 1]
        i = k - rr
        if i < i0:
            continue
        orow = out[i]
        if n_used == 0:
            if not whole:
                for j in range(ja, jb):
                    orow[j] = 0
            continue
        c = i - i0 + rr
        for j in range(ja, jb):
            orow[j] = 0
        for d in range(-rr, rr + 1):
            sl = (c + d) & (nr - 1)
            if used[sl]:
                ht = ring[sl, rr - abs(d)]
                for j in range(ja, jb):
                    orow[j] |= ht[j]


@numba.njit(cache=True, nogil=True)
def _finalize(lab_pad, ord_pad, drop_pad, use_drop, comp_of, total_off, comp_pad, lo, hi):
    """Per pixel: the final component (comp_pad, 0: none) and the order in its frame (ord_pad);
    pixels flagged in drop_pad (near phase cuts: they may see both surfaces) are left out.
    Every pixel of comp_pad is written once: zero outside the row spans (no pixel is labelled
    there), the component inside. Returns the number of pixels dropped."""
    hp, wp = lab_pad.shape
    comp_pad[0].fill(0)
    comp_pad[hp - 1].fill(0)
    n = 0
    for i in range(1, hp - 1):
        lr = lab_pad[i]
        orr = ord_pad[i]
        dr = drop_pad[i]
        cr = comp_pad[i]
        a = min(max(lo[i], 0), wp)
        b = max(min(hi[i] + 1, wp), a)
        for j in range(np.uint64(0), np.uint64(a)):  # unsigned: no negative-index checks
            cr[j] = 0
        for j in range(np.uint64(b), np.uint64(wp)):
            cr[j] = 0
        for j in range(np.uint64(a), np.uint64(b)):
            lp = lr[j]
            c = 0
            if lp > 0:
                c = comp_of[lp]
                if c > 0 and use_drop and dr[j] != 0:
                    c = 0
                    n += 1
                if c > 0:
                    orr[j] += total_off[lp]
            cr[j] = c
    return n


@numba.njit(cache=True, nogil=True)
def _erode_open_borders(comp_pad, qbin_pad, lo, hi, marks):
    """Drop the pixels of a component next to a usable pixel outside it (a pixel that the
    unwrapping left out or gave to another component): the border of a region that stops without
    a visible reason is where a missed discontinuity would put its first wrong pixel.
    Returns the number of pixels dropped."""
    hp, wp = comp_pad.shape
    one = np.uint64(1)
    uwp = np.uint64(wp)
    cf = comp_pad.ravel()
    qf = qbin_pad.ravel()
    mf = marks.ravel()
    n = 0
    for i in range(1, hp - 1):
        row = np.uint64(i * wp)
        start = row + np.uint64(max(lo[i], 1))
        stop = row + np.uint64(max(min(hi[i], wp - 2) + 1, 1))
        for p in range(start, stop):
            c = cf[p]
            mf[p] = 0
            if c <= 0:
                continue
            bad = False
            for q in (p - one, p + one, p - uwp, p + uwp):
                if qf[q] != _INVALID and cf[q] != c:
                    bad = True
            if bad:
                mf[p] = 1
    for i in range(1, hp - 1):
        row = np.uint64(i * wp)
        start = row + np.uint64(max(lo[i], 1))
        stop = row + np.uint64(max(min(hi[i], wp - 2) + 1, 1))
        for p in range(start, stop):
            if mf[p] != 0:
                cf[p] = 0
                n += 1
    return n


@numba.njit(cache=True, nogil=True)
def _resolve(comp_pad, ord_pad, order_out, comp_out, sizes):
    """Unpadded component and fringe order of every pixel; the pixels per component."""
    hp, wp = comp_pad.shape
    for i in range(1, hp - 1):
        for j in range(1, wp - 1):
            c = comp_pad[i, j]
            if c <= 0:
                continue
            comp_out[i - 1, j - 1] = c
            order_out[i - 1, j - 1] = ord_pad[i, j]
            sizes[c] += 1


# --------------------------------------------------------------------------- driver


class _Regions(NamedTuple):
    """The unwrapping on padded arrays. ``lab_pad`` holds the final component of each pixel
    (``comp_of`` is the identity and ``total_off`` zero then: the kernels that take provisional
    labels and their tables take these as well)."""

    lab_pad: np.ndarray  # (H+2, W+2) int32, component (<= 0: none)
    ord_pad: np.ndarray  # (H+2, W+2) int32, fringe order in the component's frame
    comp_of: np.ndarray  # (n_components + 1,) int32, identity
    total_off: np.ndarray  # (n_components + 1,) int32, zeros
    n_components: int
    n_rejected: int
    n_dropped: int
    row_lo: np.ndarray  # (H+2,) first usable column of each padded row
    row_hi: np.ndarray  # (H+2,) last usable column (< row_lo: none)
    sizes: np.ndarray  # (n_components + 1,) int64, pixels per component before the drops at cuts and borders


def _manhattan_dilate(src: np.ndarray, r: int, dst: np.ndarray) -> np.ndarray:
    """``dst`` = ``src`` (uint8) dilated by the diamond of the pixels within Manhattan distance ``r``
    (> 0), nothing from outside the image: ``r`` passes of the 3x3 cross (the diamond is their
    Minkowski sum; OpenCV's cross passes take about 0.7x the time of one pass of the diamond)."""
    return cv2.dilate(src, _cross(), dst=dst, iterations=r, borderType=cv2.BORDER_CONSTANT, borderValue=0)


@functools.cache
def _cross() -> np.ndarray:
    """The 3x3 cross structuring element (uint8), built once."""
    return cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def _check_settings(settings: UnwrapSettings) -> None:
    if not (0 < settings.max_jump < np.pi):
        raise DecodeError(f"max_jump: expected a value in (0, pi) rad, got {settings.max_jump}")
    if not settings.max_curvature > 0:
        raise DecodeError(f"max_curvature: expected a positive value (rad), got {settings.max_curvature}")
    if settings.ordering_min_step < 0 or settings.ordering_noise_dn < 0:
        raise DecodeError(f"ordering_min_step, ordering_noise_dn: expected >= 0, got "
                          f"{settings.ordering_min_step}, {settings.ordering_noise_dn}")
    if not settings.texture_step > 0:
        raise DecodeError(f"texture_step: expected a positive relative step, got {settings.texture_step}")
    if settings.cut_drop_radius < -1:
        raise DecodeError(f"cut_drop_radius: expected >= -1 pixels, got {settings.cut_drop_radius}")
    if settings.cut_margin < 0 or settings.max_growth < 0:
        raise DecodeError(f"cut_margin, max_growth: expected >= 0 pixels, got "
                          f"{settings.cut_margin}, {settings.max_growth}")
    if settings.min_component < 1:
        raise DecodeError(f"min_component: expected at least 1 pixel, got {settings.min_component}")


def _unwrap_regions(ws: Workspace, avg_pad: np.ndarray | None, mod_pad: np.ndarray | None, ordering: int,
                    settings: UnwrapSettings, spans_ready: bool = False) -> _Regions:
    """Stages 1-3 on the workspace's padded phi_pad / valid_pad (1-pixel invalid border); the
    row spans of valid pixels are computed unless ``spans_ready`` (the fringe kernel gives them)."""
    phi_pad, valid_pad = ws.phi_pad, ws.valid_pad
    scale = N_BINS / settings.max_curvature
    qbin_pad, kr_pad, kd_pad, cut_pad = ws.qbin_pad, ws.kr_pad, ws.kd_pad, ws.cut_pad
    oc = 4.0 * math.sqrt(2.0 / 3.0) * settings.ordering_noise_dn
    lo, hi = ws.row_lo, ws.row_hi
    if not spans_ready:
        _row_spans(valid_pad, lo, hi)
    texture_code = 0 if avg_pad is None else (1 if settings.texture_vertical_only else 2)
    i0, i1, j0, j1 = _edges_kernel(
        phi_pad, valid_pad, phi_pad if avg_pad is None else avg_pad, texture_code, settings.texture_valleys,
        phi_pad if mod_pad is None else mod_pad, mod_pad is not None, int(ordering), oc, settings.ordering_min_step,
        scale, settings.max_jump, settings.texture_step, settings.texture_min_dn, qbin_pad, kr_pad, kd_pad, cut_pad,
        lo, hi, ws.row_cut)
    r = settings.cut_margin
    near_pad = cut_pad
    if r > 0:
        near_pad = ws.near_pad
        if i1 >= i0:  # only the box of the spans is read (and every cut pixel is in it)
            _manhattan_dilate(cut_pad[i0:i1 + 1, j0:j1 + 1], r, near_pad[i0:i1 + 1, j0:j1 + 1])
    lab_pad, ord_pad = ws.lab_pad, ws.ord_pad
    n_labels, n_rej, n_rest = _core_regions(qbin_pad, near_pad, kr_pad, kd_pad, lab_pad, ord_pad, ws.parent,
                                            ws.offs, ws.label_size, ws.rest, lo, hi)
    # labels n_labels + 1 + r: pixels grown from root r
    n_tab = n_labels + 1
    root_of, off_of, root_size = ws.root_of[:2 * n_tab], ws.off_of[:2 * n_tab], ws.root_size[:n_tab]
    _flatten(ws.parent, ws.offs, n_labels, ws.label_size, root_of, off_of, root_size)
    g_rej, m = _grow(qbin_pad, kr_pad, kd_pad, lab_pad, ord_pad, root_of, off_of, root_size, settings.max_growth,
                     ws.rest, n_rest, n_labels + 1, ws.c_p, ws.c_q, ws.depth, ws.queued, ws.nxt)
    # components by size; the small ones are dropped
    comp_of, sizes = ws.comp_of[:2 * n_tab], ws.sizes[:n_tab]
    n_comp, n_dropped = _rank_components(root_size, root_of, settings.min_component, comp_of, sizes)
    n_dropped = int(n_dropped)
    if m and n_comp > 1:
        n_dropped += _drop_at_contacts(lab_pad, n_labels, comp_of, ws.c_p, ws.c_q, m, r + 1, lo, hi)
    use_drop = settings.cut_drop_radius >= 0
    # the phase cuts (texture cuts sit on real surface), dilated by cut_drop_radius into near_pad
    # (drop_pad is not written then), else into drop_pad
    rd = max(settings.cut_drop_radius, 0)
    drop_pad = ws.near_pad if rd > 0 else ws.drop_pad
    _dilate_cuts(cut_pad, ws.row_cut, _PHASE_CUT, rd, drop_pad, i0 - rd, i1 + rd, j0 - rd, j1 + rd, True)
    n_dropped += _finalize(lab_pad, ord_pad, drop_pad, use_drop, comp_of, off_of, ws.comp_pad, lo, hi)
    if settings.erode_open_borders:
        n_dropped += _erode_open_borders(ws.comp_pad, qbin_pad, lo, hi, ws.grown_pad)
    n_comp = int(n_comp)
    return _Regions(ws.comp_pad, ord_pad, np.arange(n_comp + 1, dtype=np.int32), np.zeros(n_comp + 1, np.int32),
                    n_comp, int(n_rej + g_rej), n_dropped, lo, hi, sizes[:n_comp + 1].copy())


def infer_ordering(wrapped_phase: np.ndarray, valid: np.ndarray) -> int:
    """+1 or -1 when the wrapped phase clearly increases or decreases along image rows, else 0.

    On any surface seen by both devices of a rig with a horizontal baseline and
    vertical fringes, the projector column is monotonic along the camera's rows
    (the epipolar lines); 0 when fewer than 97% of the clear steps agree.
    """
    phi = np.asarray(wrapped_phase, np.float32)
    valid = np.asarray(valid, bool)
    ok = valid[:, 1:] & valid[:, :-1]
    d = phi[:, 1:] - phi[:, :-1]
    d = np.where(d > np.pi, d - 2 * np.pi, np.where(d < -np.pi, d + 2 * np.pi, d))[ok]
    d = d[np.abs(d) > 0.05]
    if d.size < 100:
        return 0
    pos = float(np.mean(d > 0))
    if pos >= 0.97:
        return 1
    if pos <= 0.03:
        return -1
    return 0


def unwrap_phase(wrapped_phase, valid=None, *, average=None, modulation=None, ordering="auto",
                 settings: UnwrapSettings = UnwrapSettings()) -> UnwrapResult:
    """Unwrap a wrapped phase map (see the module docstring for the method).

    Parameters
    ----------
    wrapped_phase : (H, W) float, rad
    valid : (H, W) bool or None; pixels that may be unwrapped (default: the finite ones)
    average : (H, W) float or None, DN; the average intensity ``A``. With it, steps of the
        shading (``settings.texture_step``) also cut: safer at silhouettes, but it cuts at
        albedo edges too.
    modulation : (H, W) float or None, DN; the modulation ``B``, for a noise-adaptive
        tolerance of the ordering test
    ordering : +1, -1, 0, None or "auto"; the sign of the wrapped phase's steps along image
        rows on every surface both devices see (vertical fringes, horizontal baseline);
        0 or None: no ordering test; "auto": :func:`infer_ordering`.
    settings : UnwrapSettings

    Returns
    -------
    UnwrapResult; the unwrapped phase is ``result.unwrapped_phase(wrapped_phase)``.
    """
    phi = np.asarray(wrapped_phase)
    if phi.ndim != 2 or phi.dtype.kind != "f":
        raise DecodeError(f"wrapped_phase: expected an (H, W) float array, got {phi.dtype} of shape {phi.shape}")
    h, w = phi.shape
    finite = np.isfinite(phi)
    if valid is None:
        valid = finite
    else:
        valid = np.asarray(valid)
        if valid.shape != phi.shape:
            raise DecodeError(f"valid: expected shape {phi.shape} like wrapped_phase, got {valid.shape}")
        valid = valid.astype(bool) & finite
    _check_settings(settings)

    def padded(name, arr, dtype):
        if arr is None:
            return None
        arr = np.asarray(arr, dtype)
        if arr.shape != phi.shape:
            raise DecodeError(f"{name}: expected shape {phi.shape} like wrapped_phase, got {arr.shape}")
        out = np.zeros((h + 2, w + 2), dtype)
        out[1:-1, 1:-1] = np.where(np.isfinite(arr), arr, 0) if dtype == np.float32 else arr
        return out

    ws = Workspace(h, w)
    ws.phi_pad[1:-1, 1:-1] = np.where(finite, phi, 0.0)
    ws.valid_pad[1:-1, 1:-1] = valid
    avg_pad = padded("average", average, np.float32)
    mod_pad = padded("modulation", modulation, np.float32)
    if ordering is None:
        ordering = 0
    elif isinstance(ordering, str):
        if ordering != "auto":
            raise DecodeError(f"ordering: expected +1, -1, 0, None or 'auto', got {ordering!r}")
        ordering = infer_ordering(phi, valid)
    elif ordering not in (-1, 0, 1):
        raise DecodeError(f"ordering: expected +1, -1, 0, None or 'auto', got {ordering!r}")
    reg = _unwrap_regions(ws, avg_pad, mod_pad, int(ordering), settings)
    order = np.zeros((h, w), np.int32)
    comp = np.zeros((h, w), np.int32)
    sizes = np.zeros(reg.n_components + 1, np.int64)
    _resolve(reg.lab_pad, reg.ord_pad, order, comp, sizes)
    return UnwrapResult(fringe_order=order, labels=comp, component_sizes=sizes, n_rejected=reg.n_rejected,
                        n_dropped=reg.n_dropped)
