"""Fringe orders of the unwrapped components that the marker does not reach.

The unwrapping (:mod:`rig.decode.unwrap`) refuses to join regions across a
doubtful edge, so a face falls into several components: the marker anchors
one of them (:mod:`rig.decode.marker`), the others (the neck behind the chin's
shadow, the lips and nostrils behind an albedo edge) have fringe orders
relative to an unknown start. :func:`anchor_components` finds the order offset
of such a component relative to an anchored one from what lies between them
along image rows and columns, and keeps it only when the evidence is
unanimous; :func:`fill_holes` then unwraps, piece by piece, the pixels left out
inside one anchored component (the rings the texture cuts leave around the eyes,
the slivers they cut the lips into).

Evidence, per step from a labelled pixel ``a`` of component ``C_a`` to the
next labelled pixel ``b`` of another component ``C_b`` on the same row (or
column), at most ``max_gap`` pixels apart:

* **Projector shadow** (rows only, the epipolar lines). The gap holds one run
  of at least ``min_shadow_px`` unusable pixels that see a surface
  (``A >= shadow_min_dn``) without fringes (``B / A`` at most ``shadow_ratio``
  times that of the run's ends in most of them, twice that in all), and the
  end on the side away from the projector, where the shadowed surface is, is a
  sharp edge of the light (``sharp_ratio``). Every projector ray that passes the
  occluder's edge lands on the shadowed surface at that end, so the projector
  coordinate, and with it the absolute phase, is the same at both ends of the
  run. The phase is chained to the last usable pixel on each side and continued
  by half a pixel with its local slope; ``k_b - k_a`` is the rounded difference.
  This is the evidence that anchors the neck.
* **Surface gap** (every pixel between is usable: the unwrapping dropped them
  at a texture cut). The wrapped phase is chained through them (each step at
  most ``max_jump``, along rows not against the rig's ordering) and must agree,
  to ``linear_tolerance``, with a straight continuation of the slopes on both
  sides. A depth step of a whole fringe passes this test just as an albedo edge
  does (the jaw line over the neck of the simulated face does, with dozens of
  unanimous wrong votes), so surface gaps count only between a component and
  one that encloses it: at least ``min_enclosure`` of its *exits* (the ends of
  its runs along rows and columns, and what lies within ``max_gap`` beyond)
  meet the other component. Islands inside the face (lips, nostrils) are
  enclosed; the neck, which reaches the image border, is not (0.36-0.41 on the
  simulated poses).

Each step gives an estimate ``e = k_b - k_a`` (a real number); per pair of
components and kind of evidence, the estimates within ``tolerance`` of an
integer vote for it. An offset is accepted when the winner has at least
``min_shadow_votes`` (shadows) or ``min_votes`` (surface gaps) votes, no other
integer has more than ``max_dissent`` of its votes, and the median distance of
its estimates from it is at most ``tolerance / 2``; when both kinds of evidence
exist for an enclosed pair they must agree. Offsets propagate from the marker's
component through accepted pairs; if two accepted pairs disagree anywhere (a
loop whose offsets don't add up), none is trusted.

What this cannot see: a component enclosed by the anchored one across a depth
step of a whole fringe (an object in front of the face seen through a ring of
it, with no shadow and no cut of the phase between them) would be joined with
a wrong order; a component with neither a shadow nor enclosure (the neck when
the chin casts no shadow on it) stays unanchored and is left out.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from rig.decode._kernels import trailing_zeros
from rig.decode.errors import DecodeError
from rig.decode.unwrap import _UNREL  # the unwrapping's code of an unreliable edge

__all__ = ["AnchorSettings", "ComponentAnchors", "anchor_components", "pair_links"]

_TWO_PI = 2 * math.pi
_SURFACE = 0
_SHADOW = 1


class AnchorSettings(NamedTuple):
    """Thresholds of :func:`anchor_components`.

    Attributes
    ----------
    max_gap : int, pixels; longest gap between two components that a path crosses
    max_jump : float, rad; largest wrapped step chained through a surface gap
    linear_tolerance : float, rad; largest difference between the chained phase across a surface
        gap and the straight continuation of the slopes on both sides
    shadow_min_dn : float, DN; smallest average intensity of a shadow pixel (it sees a surface under
        the room light; darker pixels may see nothing)
    shadow_ratio : float; largest ``B / A`` of a shadow pixel, relative to the smaller ``B / A`` of the
        two ends
    tolerance : float, fringes; an estimate votes for the nearest integer when it is this close
    min_votes : int; fewest votes of an accepted offset
    max_dissent : float; largest votes of any other offset, as a fraction of the winner's
    use_columns : bool; also cross surface gaps along image columns
    sharp_ratio : float; at the shadowed surface's end of a shadow, ``B / A`` of the last usable pixel
        over that two pixels further from the shadow must be at least this (a cast shadow's edge is
        sharp; the fading edge of grazing light is not)
    min_shadow_px : int, pixels; shortest shadow (a pixel or two without fringes at an edge are mixed
        pixels more often than a shadow)
    min_shadow_votes : int; fewest shadow votes of an offset accepted from shadows alone
    min_enclosure : float; surface gaps link two components only when one is an island in the other:
        at least this fraction of its exits (the ends of its runs along rows and columns) meet the other
        within ``max_gap``
    """

    max_gap: int = 48
    max_jump: float = 2.0
    linear_tolerance: float = 1.0
    shadow_min_dn: float = 3.0
    shadow_ratio: float = 0.35
    tolerance: float = 0.2
    min_votes: int = 12
    max_dissent: float = 0.1
    use_columns: bool = True
    sharp_ratio: float = 0.75
    min_shadow_px: int = 3
    min_shadow_votes: int = 8
    min_enclosure: float = 0.9


class ComponentAnchors(NamedTuple):
    """Fringe-order offsets of the components.

    Attributes
    ----------
    offsets : (n_components + 1,) int32; absolute phase = relative phase + 2 pi * offsets[c]
    anchored : (n_components + 1,) bool; index 0 (no component) False
    n_anchored : int, components with an offset (the marker's included)
    votes : (n_components + 1,) int64, votes of the accepted link that anchored each component
        (0 for the marker's and unanchored ones)
    dissent : (n_components + 1,) float64, the runner-up's votes over the winner's on that link
    residual : (n_components + 1,) float64, fringes, median distance of the winner's estimates from it
    via : (n_components + 1,) int8, the evidence of that link: 0 a surface gap (the component is an
        island of the same surface), 1 a projector shadow (another surface); -1 for the marker's
        component and the unanchored ones
    """

    offsets: np.ndarray
    anchored: np.ndarray
    n_anchored: int
    votes: np.ndarray
    dissent: np.ndarray
    residual: np.ndarray
    via: np.ndarray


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
    their exits (:func:`_exits`): at each of them the set-up of this inlined body with its twenty array
    arguments cost more than the step itself (0.45 of the sweep's 0.8 ms on a 640x480 face)."""
    cap = out_a.size
    di = 0 if axis == 0 else 1
    dj = 1 if axis == 0 else 0
    i = line if axis == 0 else t
    j = t if axis == 0 else line
    if last >= 0 and t - last > 1 and t - last - 1 <= max_gap:
        ia = line if axis == 0 else last
        ja = last if axis == 0 else line
        ca = lab[ia, ja]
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


def _check(settings: AnchorSettings) -> None:
    if settings.max_gap < 1:
        raise DecodeError(f"max_gap: expected at least 1 pixel, got {settings.max_gap}")
    if not 0 < settings.tolerance < 0.5:
        raise DecodeError(f"tolerance: expected a value in (0, 0.5) fringes, got {settings.tolerance}")
    if settings.min_votes < 1:
        raise DecodeError(f"min_votes: expected at least 1, got {settings.min_votes}")
    if not 0 <= settings.max_dissent < 1:
        raise DecodeError(f"max_dissent: expected a value in [0, 1), got {settings.max_dissent}")


@numba.njit(cache=True, nogil=True)
def _tally(a, b, e, kind, want, tolerance, out_lo, out_hi, out_k, out_votes, out_runner, out_med, out_n_out):
    """Votes per unordered component pair among the estimates of one kind (see :func:`pair_links`).
    Returns the number of pairs."""
    m = a.size
    n_pairs = 0
    used = np.zeros(m, np.uint8)
    ks = np.empty(m, np.int64)
    rs = np.empty(m, np.float64)
    for s in range(m):
        if used[s] or kind[s] != want:
            continue
        lo = min(a[s], b[s])
        hi = max(a[s], b[s])
        n = 0
        n_out = 0
        for t in range(s, m):
            if used[t] or kind[t] != want or min(a[t], b[t]) != lo or max(a[t], b[t]) != hi:
                continue
            used[t] = 1
            et = e[t] if a[t] == lo else -e[t]
            kt = math.floor(et + 0.5)
            rt = abs(et - kt)
            if rt <= tolerance:
                ks[n] = np.int64(kt)
                rs[n] = rt
                n += 1
            else:
                n_out += 1
        best_k = 0
        best = 0
        runner = 0
        for u in range(n):
            seen = False
            for v in range(u):
                if ks[v] == ks[u]:
                    seen = True
                    break
            if seen:
                continue
            c = 0
            for v in range(u, n):
                if ks[v] == ks[u]:
                    c += 1
            if c > best:
                runner = best
                best = c
                best_k = ks[u]
            elif c > runner:
                runner = c  # a tie with the best counts as the runner-up
        med = np.nan
        if best > 0:
            sel = np.empty(best, np.float64)
            q = 0
            for u in range(n):
                if ks[u] == best_k:
                    sel[q] = rs[u]
                    q += 1
            med = np.median(sel)
        out_lo[n_pairs] = lo
        out_hi[n_pairs] = hi
        out_k[n_pairs] = best_k
        out_votes[n_pairs] = best
        out_runner[n_pairs] = runner
        out_med[n_pairs] = med
        out_n_out[n_pairs] = n_out
        n_pairs += 1
    return n_pairs


@numba.njit(cache=True, nogil=True)
def _tally_kinds(a, b, e, kind, tolerance):
    """:func:`_tally` of both kinds of evidence (_SURFACE, _SHADOW) in one call: (the number of pairs of each
    (2,) int64, their low and high components, offsets, votes, runner-up votes and estimates outside the
    tolerance (2, 6, m) int64, their median residuals (2, m) float64)."""
    m = a.size
    ints = np.empty((2, 6, m), np.int64)
    med = np.empty((2, m), np.float64)
    counts = np.empty(2, np.int64)
    for want in range(2):
        counts[want] = _tally(a, b, e, kind, want, tolerance, ints[want, 0], ints[want, 1], ints[want, 2],
                              ints[want, 3], ints[want, 4], med[want], ints[want, 5])
    return counts, ints, med


@numba.njit(cache=True, nogil=True)
def _enclosure(exit_from, exit_to, n):
    """(n + 1, n + 1) float64: per component (row), the fraction of its exits that meet each component
    (column; 0: none), from the exits of :func:`_evidence`."""
    exits = np.zeros((n + 1, n + 1), np.float64)
    for x in range(exit_from.size):
        exits[exit_from[x], exit_to[x]] += 1.0
    for a in range(n + 1):
        total = 0.0
        for b in range(n + 1):
            total += exits[a, b]
        total = max(total, 1.0)
        for b in range(n + 1):
            exits[a, b] = exits[a, b] / total
    return exits


def pair_links(estimates_a: np.ndarray, estimates_b: np.ndarray, estimates: np.ndarray, settings: AnchorSettings,
               kinds: np.ndarray | None = None, kind: int = 0) -> dict[tuple[int, int], tuple[int, int, int, float, int]]:
    """Per unordered component pair (low, high): (offset k_high - k_low, votes, runner-up votes,
    median residual in fringes, estimates outside the tolerance), for the pairs with any estimate
    (of the given ``kind`` when ``kinds`` is given)."""
    a = np.ascontiguousarray(estimates_a, np.int64)
    b = np.ascontiguousarray(estimates_b, np.int64)
    e = np.ascontiguousarray(estimates, np.float64)
    kk = np.zeros(a.size, np.int8) if kinds is None else np.ascontiguousarray(kinds, np.int8)
    want = 0 if kinds is None else int(kind)
    m = a.size
    ints = np.empty((6, m), np.int64)
    med = np.empty(m, np.float64)
    n = _tally(a, b, e, kk, want, float(settings.tolerance), ints[0], ints[1], ints[2], ints[3], ints[4], med, ints[5])
    return _links_of(ints[:, :n], med[:n])


def _links_of(ints: np.ndarray, med: np.ndarray) -> dict[tuple[int, int], tuple[int, int, int, float, int]]:
    """:func:`pair_links`' dictionary from :func:`_tally`'s outputs for its pairs: ``ints`` (6, n) int64
    (low and high components, offsets, votes, runner-up votes, estimates outside the tolerance),
    ``med`` (n,) float64 median residuals."""
    lo, hi, k, votes, runner, n_out = ints.tolist()
    med = med.tolist()
    return {(lo[i], hi[i]): (k[i] if votes[i] else 0, votes[i], runner[i], med[i], n_out[i]) for i in range(len(lo))}


def anchor_components(phi_pad: np.ndarray, mod_pad: np.ndarray, avg_pad: np.ndarray, valid_pad: np.ndarray,
                      comp_pad: np.ndarray, ord_pad: np.ndarray, n_components: int, anchor: int, anchor_offset: int,
                      ordering: int, shadow_side: int, settings: AnchorSettings = AnchorSettings(), *,
                      row_lo: np.ndarray | None = None, row_hi: np.ndarray | None = None) -> ComponentAnchors:
    """Fringe-order offsets of the components reachable from the anchored one (see the module docstring).

    Parameters
    ----------
    phi_pad, mod_pad, avg_pad : (H+2, W+2) float32, wrapped phase (rad), ``B`` and ``A`` (DN), padded
    valid_pad : (H+2, W+2) uint8, usable pixels (0 on the border)
    comp_pad : (H+2, W+2) int32, component of each pixel (0: none), 1 .. n_components
    ord_pad : (H+2, W+2) int32, fringe order of each pixel relative to its component
    n_components : int
    anchor : int, the component the marker anchors (1 .. n_components)
    anchor_offset : int, its offset (absolute = relative + 2 pi * anchor_offset)
    ordering : +1, -1 or 0, the rig's ordering sign along rows
    shadow_side : +1 when the projector is on the camera's right (image +x: shadows fall to the left of
        their occluders), -1 on its left, 0 to use no shadows
    settings : AnchorSettings
    row_lo, row_hi : (H+2,) int64 or None, first and last usable column of each padded row (the
        decoder's; default: every column)

    Returns
    -------
    ComponentAnchors
    """
    _check(settings)
    shape = np.shape(comp_pad)
    for name, arr in (("phi_pad", phi_pad), ("mod_pad", mod_pad), ("avg_pad", avg_pad), ("valid_pad", valid_pad),
                      ("ord_pad", ord_pad)):
        if np.shape(arr) != shape or len(shape) != 2:
            raise DecodeError(f"{name}: expected a 2-D array of the shape of comp_pad {shape}, got {np.shape(arr)}")
    n = int(n_components)
    if not 1 <= anchor <= n:
        raise DecodeError(f"anchor: expected a component in 1..{n}, got {anchor}")
    offsets = np.zeros(n + 1, np.int32)
    anchored = np.zeros(n + 1, bool)
    votes = np.zeros(n + 1, np.int64)
    dissent = np.zeros(n + 1, np.float64)
    residual = np.zeros(n + 1, np.float64)
    via = np.full(n + 1, -1, np.int8)
    offsets[anchor] = anchor_offset
    anchored[anchor] = True
    if n > 1:
        hp, wp = comp_pad.shape
        if row_lo is None or row_hi is None:
            row_lo = np.zeros(hp, np.int64)
            row_hi = np.full(hp, wp - 1, np.int64)
        cap = 32768
        ea = np.empty(cap, np.int32)
        eb = np.empty(cap, np.int32)
        ee = np.empty(cap, np.float64)
        ek = np.empty(cap, np.int8)
        xf = np.empty(2 * cap, np.int32)
        xt = np.empty(2 * cap, np.int32)
        m, mx = _evidence(phi_pad, mod_pad, avg_pad, valid_pad, comp_pad, ord_pad, int(settings.max_gap),
                          float(settings.max_jump), float(settings.linear_tolerance), float(settings.shadow_min_dn),
                          float(settings.shadow_ratio), int(ordering), int(shadow_side), float(settings.sharp_ratio),
                          int(settings.min_shadow_px), bool(settings.use_columns), row_lo, row_hi, ea, eb, ee, ek,
                          xf, xt)
        enclosure = _enclosure(xf[:mx], xt[:mx], n)
        # per unordered pair and kind of evidence, as pair_links gives them (one kernel call for both)
        counts, ints, meds = _tally_kinds(ea[:m], eb[:m], ee[:m], ek[:m], float(settings.tolerance))
        by_shadow, by_surface = (_links_of(ints[want, :, :counts[want]], meds[want, :counts[want]])
                                 for want in (_SHADOW, _SURFACE))

        def clear(link, min_votes):
            k, nv, runner, med, _ = link
            return nv >= min_votes and runner <= settings.max_dissent * nv and med <= settings.tolerance / 2

        accepted = {}
        for pair in set(by_shadow) | set(by_surface):
            lo, hi = pair
            sh = by_shadow.get(pair)
            su = by_surface.get(pair)
            enclosed = max(enclosure[lo, hi], enclosure[hi, lo]) >= settings.min_enclosure
            sh_ok = sh is not None and clear(sh, settings.min_shadow_votes)
            su_ok = su is not None and enclosed and clear(su, settings.min_votes)
            if su_ok and sh is not None and sh[1] and sh[0] != su[0]:
                continue  # the two kinds of evidence disagree
            if su_ok:
                accepted[pair] = (su[0], su[1], su[2] / su[1], su[3], _SURFACE)
            elif sh_ok:
                accepted[pair] = (sh[0], sh[1], sh[2] / sh[1], sh[3], _SHADOW)
        # propagate from the anchor (breadth first); conflicts leave the component out
        neighbours: dict[int, list[tuple[int, int, tuple]]] = {}
        for (lo, hi), link in accepted.items():
            neighbours.setdefault(lo, []).append((hi, link[0], link))
            neighbours.setdefault(hi, []).append((lo, -link[0], link))
        proposed: dict[int, set[int]] = {anchor: {int(anchor_offset)}}
        frontier = [anchor]
        while frontier:
            nxt = []
            for c in frontier:
                for d, dk, link in neighbours.get(c, []):
                    proposed.setdefault(d, set()).add(int(offsets[c]) + dk)
                    if not anchored[d]:
                        offsets[d] = offsets[c] + dk
                        votes[d], dissent[d], residual[d], via[d] = link[1], link[2], link[3], link[4]
                        anchored[d] = True
                        nxt.append(d)
            frontier = nxt
        if any(len(ks) > 1 for ks in proposed.values()):
            # two accepted links disagree somewhere: none of them is trusted
            anchored[:] = False
            anchored[anchor] = True
        votes[~anchored] = 0
        offsets[~anchored] = 0
        offsets[anchor] = anchor_offset
    via[~anchored] = -1
    return ComponentAnchors(offsets=offsets, anchored=anchored, n_anchored=int(anchored.sum()), votes=votes,
                            dissent=dissent, residual=residual, via=via)


@numba.njit(cache=True, nogil=True)
def _merge(comp_pad, ord_pad, target, shift, lo, hi):
    """Relabel every pixel of a component with shift[c] != _NO_SHIFT as ``target`` and add shift[c]
    to its order (so that it is in the target's frame). Returns the number of pixels moved."""
    hp, wp = comp_pad.shape
    n = 0
    other = np.zeros((wp + 7) // 8 * 8, np.uint8)  # per column of a row: a pixel of another component
    words = other.view(np.uint64)
    for i in range(1, hp - 1):
        cr = comp_pad[i]
        orr = ord_pad[i]
        ja = max(lo[i], 0)
        jb = max(hi[i] + 1, 0)
        # branch-free, then only those pixels (most are the target's), skipping eight at a time
        for x in range(np.uint64(ja), np.uint64(jb)):  # unsigned: no negative-index checks
            c = cr[x]
            other[x] = np.uint8(1) if (c > 0) & (c != target) else np.uint8(0)
        j = ja - 1
        while j + 1 < jb:
            j += 1
            if j & 7 == 0 and j + 8 <= jb and words[j >> 3] == 0:
                j += 7
                continue
            if other[j] == 0:
                continue
            c = cr[j]
            if shift[c] != _NO_SHIFT:
                cr[j] = target
                orr[j] += shift[c]
                n += 1
    return n


_NO_SHIFT = np.int32(-(2 ** 31))


def merge_anchored(comp_pad: np.ndarray, ord_pad: np.ndarray, anchors: ComponentAnchors, target: int,
                   row_lo: np.ndarray, row_hi: np.ndarray, only_via: int | None = None) -> int:
    """Fold the anchored components into component ``target`` in place (decoder work arrays).

    ``comp_pad`` / ``ord_pad`` (H+2, W+2) int32 are the decoder's own scratch arrays (not a caller's);
    each anchored pixel gets the label ``target`` and its order in the target's frame, so that
    absolute phase = relative phase + 2 pi * anchors.offsets[target] everywhere. ``row_lo`` /
    ``row_hi``: the first and last usable column of each padded row. ``only_via``: fold only the
    components anchored through that kind of evidence (``anchors.via``). Returns the pixels moved.
    """
    shift, moving = _merge_shift(anchors.anchored, anchors.offsets, anchors.via, int(target),
                                 0 if only_via is None else int(only_via), only_via is not None)
    if not moving:
        return 0
    return int(_merge(comp_pad, ord_pad, int(target), shift, row_lo, row_hi))


@numba.njit(cache=True, nogil=True)
def _merge_shift(anchored, offsets, via, target, only_via, use_via):
    """(n_components + 1,) int32 order shift of each component that :func:`merge_anchored` folds into
    ``target`` (its offset minus the target's; _NO_SHIFT for the others and the target), and whether
    there is any."""
    shift = np.empty(anchored.size, np.int32)
    moving = False
    for c in range(anchored.size):
        if anchored[c] and (not use_via or via[c] == only_via) and c != target:
            shift[c] = offsets[c] - offsets[target]
        else:
            shift[c] = _NO_SHIFT
        moving |= shift[c] != _NO_SHIFT
    return shift, moving


_TARGET = -1  # piece index of the anchored component in the links of fill_holes
_BLOCKING = 0  # kinds of component in fill_holes
_ANCHORED = 1
_FILLABLE = 2
_OPEN = 0  # piece states of fill_holes
_KEPT = 1
_REFUSED = 2


@numba.njit(inline="always", cache=True, nogil=True)
def _step_order(pf, p, q, max_jump, ordering, sgn):
    """Order of q minus order of p across the edge p -> q from the wrapped step (``sgn`` +1: q is right
    of p, -1: left, 0: along a column); _UNREL when the step is too large or against the ordering."""
    d = pf[q] - pf[p]
    m = math.floor(d / _TWO_PI + 0.5)
    d = d - _TWO_PI * m
    if abs(d) > max_jump or (ordering != 0 and sgn != 0 and d * ordering * sgn < -0.1):
        return _UNREL
    return -m  # = floor((pf[p] + d - pf[q]) / 2 pi + 0.5): pf[p] + d - pf[q] is -2 pi m but for rounding


@numba.njit(inline="always", cache=True, nogil=True)
def _implied(pc, start, csr_other, csr_d, state, offset):
    """The offsets that the target and the kept pieces imply for piece pc through its links (at
    ``start[pc]`` .. ``start[pc + 1]`` of the CSR: the piece at the other end, ``csr_other``, and the
    offset of pc minus that of the other, ``csr_d``): (how many, the first, whether they all agree, how
    many sources give them (0, 1 or 2: more), whether pc is linked to a refused piece)."""
    n_known = 0
    value = 0
    agree = True
    first = -2
    n_sources = 0
    beside_refused = False
    for x in range(start[pc], start[pc + 1]):
        other = csr_other[x]
        if other == _TARGET:
            v = csr_d[x]
        else:
            so = state[other]
            if so == _REFUSED:
                beside_refused = True
            if so != _KEPT:
                continue
            v = offset[other] + csr_d[x]
        if n_known == 0:
            value = v
        elif v != value:
            agree = False
        n_known += 1
        if n_sources == 0:
            first = other
            n_sources = 1
        elif other != first:
            n_sources = 2
    return n_known, value, agree, n_sources, beside_refused


@numba.njit(cache=True, nogil=True)
def _blob_enclosed(q0, mark, hole, stack, floor, cf, qf, uf, members, base, size, target, wp, max_blob):
    """Mark the 4-connected blob of usable, unreliable, unlabelled pixels at q0 with ``mark`` (< 0) in
    ``hole``; 1 when it has at most ``max_blob`` pixels and every pixel around it is a member of the
    hole (numbered from ``base``) or of the ``target`` component, else 0. Uses the top of ``stack``,
    above index ``floor`` (0 when it would reach it)."""
    n = stack.size
    if n - 1 <= floor:
        return 0
    hole[q0] = mark
    stack[n - 1] = q0
    depth = 1
    count = 1
    ok = 1
    while depth > 0:
        depth -= 1
        p = stack[n - 1 - depth]
        for t in range(4):
            q = p + 1 if t == 0 else (p - 1 if t == 1 else (p + wp if t == 2 else p - wp))
            if cf[q] == target:
                continue
            if cf[q] == 0 and qf[q] == 255 and uf[q] != 0:  # (usable: inside the row spans, hole is fresh)
                if hole[q] == mark:
                    continue
                if hole[q] == 0 and count < max_blob and n - 2 - depth > floor:
                    hole[q] = mark
                    count += 1
                    stack[n - 1 - depth] = q
                    depth += 1
                    continue
                ok = 0  # too large (or met another blob: none can, they are marked whole)
                continue
            kq = hole[q] - base
            if not (0 <= kq < size and members[kq] == q):
                ok = 0  # something else beside it: the silhouette, another surface, a cut
    return ok


@numba.njit(inline="always", cache=True, nogil=True)
def _reliable_needed(edge_links, dark_links, n_open, n_dark):
    """Reliable links to the anchored components that a piece beside a way to another surface needs
    (``n_open`` edges to unreliable pixels that are no island, ``n_dark`` to pixels without light): at
    least ``edge_links`` / ``dark_links``, and at least as many as such edges; 0 elsewhere."""
    need = 0
    if n_open > 0:
        need = max(edge_links, n_open)
    if n_dark > 0:
        need = max(need, max(dark_links, n_dark))
    return need


@numba.njit(inline="always", cache=True, nogil=True)
def _decide_pieces(n_pieces, n_links, link_a, link_b, link_d, state, offset, sources, witness, n_target,
                   min_links, strong_links, start, fill, csr_other, csr_d, queue, queued):
    """:func:`_fill_holes`' decision for a hole of several pieces, in ``state`` (_KEPT or _REFUSED,
    from _OPEN) and ``offset`` of each piece, from its links (``link_a``, ``link_b``, ``link_d``: see
    there); ``start`` ... ``queued`` are work arrays (the links of each piece, both ends, as CSR)."""
    for pc in range(n_pieces + 1):
        start[pc] = 0
    for e in range(n_links):
        start[link_a[e] + 1] += 1
        if link_b[e] >= 0:
            start[link_b[e] + 1] += 1
    for pc in range(n_pieces):
        start[pc + 1] += start[pc]
        fill[pc] = start[pc]
    for e in range(n_links):
        a = link_a[e]
        b = link_b[e]
        csr_other[fill[a]] = b
        csr_d[fill[a]] = link_d[e]
        fill[a] += 1
        if b >= 0:
            csr_other[fill[b]] = a
            csr_d[fill[b]] = -np.int64(link_d[e])
            fill[b] += 1
    # a piece is kept when at least min_links links to the target and to kept pieces give one
    # offset; one that gets two is refused. Then the checks (every one that fails refuses at
    # least one kept piece, so this ends), and the pieces are decided again after a failure.
    # the pieces that touch the target, in the order of their first links to it
    touching = fill  # (free after the CSR)
    n_touching = 0
    for pc in range(n_pieces):
        queued[pc] = 0
    for e in range(n_links):
        a = link_a[e]
        if link_b[e] == _TARGET and queued[a] == 0:
            touching[n_touching] = a
            queued[a] = 1
            n_touching += 1
    while True:
        # breadth first from the pieces that touch the target
        head = 0
        n_queued = 0
        for pc in range(n_pieces):
            if state[pc] == _KEPT:
                state[pc] = _OPEN
            queued[pc] = 0
        for x in range(n_touching):
            a = touching[x]
            if state[a] == _OPEN:
                queue[n_queued] = a  # (head is 0 here)
                queued[a] = 1
                n_queued += 1
        while n_queued > 0:
            pc = queue[head]
            head = head + 1 if head + 1 < n_pieces else 0
            n_queued -= 1
            queued[pc] = 0
            if state[pc] != _OPEN:
                continue
            n_known, value, agree, n_src, _ = _implied(pc, start, csr_other, csr_d, state, offset)
            if not agree:
                state[pc] = _REFUSED
            elif n_known >= min_links:
                state[pc] = _KEPT
                offset[pc] = value
                sources[pc] = n_src
                for x in range(start[pc], start[pc + 1]):
                    other = csr_other[x]
                    if other != _TARGET and state[other] == _OPEN and queued[other] == 0:
                        tail = head + n_queued
                        queue[tail - n_pieces if tail >= n_pieces else tail] = other
                        queued[other] = 1
                        n_queued += 1
        conflict = False
        for e in range(n_links):
            a = link_a[e]
            b = link_b[e]
            if state[a] != _KEPT or (b != _TARGET and state[b] != _KEPT):
                continue
            if offset[a] != (0 if b == _TARGET else offset[b]) + link_d[e]:
                conflict = True
                state[a] = _REFUSED
                if b != _TARGET:
                    state[b] = _REFUSED
        # a refused piece with a consistent frame is a witness: the target and the kept pieces
        # around it must imply one offset for it (two mean a wrong link among theirs)
        for pc in range(n_pieces):
            if state[pc] != _REFUSED or witness[pc] == 0:
                continue
            n_known, value, agree, _, _ = _implied(pc, start, csr_other, csr_d, state, offset)
            if agree:
                continue
            for x in range(start[pc], start[pc + 1]):
                other = csr_other[x]
                if other != _TARGET and state[other] == _KEPT:
                    state[other] = _REFUSED
                    conflict = True
        # beside a refused piece (a doubtful place), a piece needs the word of two sources
        for pc in range(n_pieces):
            if state[pc] == _KEPT and sources[pc] < 2 and n_target[pc] < strong_links:
                _, _, _, _, beside = _implied(pc, start, csr_other, csr_d, state, offset)
                if beside:
                    state[pc] = _REFUSED
                    conflict = True
        if not conflict:
            break


@numba.njit(cache=True, nogil=True)
def _fill_holes(phi, avg, min_dn, qbin, usable, kr, kd, near, comp, ordr, kind, max_jump, ordering, max_hole,
                min_links, hole_buf, stack_buf, members_buf, lo, hi, max_blob, frame, multi, edge_links, dark_links,
                between_links, strong_links):
    """Order the usable pixels left out inside one anchored component, piece by piece (see
    :func:`fill_holes`). Returns the number of pixels filled.

    The search of a hole notes, per member, the members beside it (``nbr``); the pieces' search notes
    the anchored pixels beside each member (``around``), so that the links need not look at the
    full-image arrays again but for the phase and the orders. A hole of one piece (most of them) is
    decided directly: what the general decision below comes to for it."""
    hp, wp = phi.shape
    cf = comp.ravel()
    of = ordr.ravel()
    qf = qbin.ravel()  # 255: not reliable
    nf = near.ravel()
    pf = phi.ravel()
    af = avg.ravel()
    uf = usable.ravel()
    krf = kr.ravel()
    kdf = kd.ravel()
    hole = hole_buf
    for i in range(1, hp - 1):  # usable pixels lie inside the row spans
        for p in range(np.uint64(i * wp + max(lo[i], 0)), np.uint64(max(i * wp + min(hi[i], wp - 1) + 1, 0))):
            hole[p] = 0  # (unsigned: no negative-index checks, a plain store loop)
    stack = stack_buf
    members = members_buf
    cap = members.size
    piece = np.empty(cap, np.int32)  # piece of each member
    rel = np.empty(cap, np.int32)  # order of each member in its piece's frame
    nbr = np.empty(4 * cap, np.int32)  # at 4 k + t: the member beside member k in direction t (-1: none)
    around = np.empty(cap, np.uint8)  # per member: bit t, an anchored pixel beside it in direction t
    state = np.empty(cap, np.int8)  # per piece
    witness = np.empty(cap, np.uint8)  # per piece: its own frame is consistent (its links can be checked)
    n_dark = np.empty(cap, np.int32)  # per piece: its edges to pixels darker than min_dn (nothing there)
    n_open = np.empty(cap, np.int32)  # per piece: its edges to usable, unreliable pixels that are no island
    n_target = np.empty(cap, np.int32)  # per piece: its links to the target
    n_reliable = np.empty(cap, np.int32)  # per piece: those of them across an edge the unwrapping trusts
    offset = np.empty(cap, np.int32)  # per piece: order in the target's frame - order in the piece's
    link_a = np.empty(4 * cap, np.int32)
    link_b = np.empty(4 * cap, np.int32)  # _TARGET: the anchored component
    link_d = np.empty(4 * cap, np.int32)  # offset[a] = offset[b] + link_d (offset[_TARGET] = 0)
    start = np.empty(cap + 1, np.int32)  # links of each piece (both ends), CSR
    fill = np.empty(cap, np.int32)
    csr_other = np.empty(8 * cap, np.int32)  # per link of each piece (CSR): the piece at its other end
    csr_d = np.empty(8 * cap, np.int64)  # and the offset of the piece minus that of the other (theirs: 0)
    queue = np.empty(cap, np.int32)  # pieces to decide (circular)
    queued = np.empty(cap, np.uint8)
    sources = np.empty(cap, np.uint8)  # per kept piece: how many sources (target, kept pieces) gave its offset
    enclosed = np.zeros(cap + 1, np.uint8)  # per blob of unreliable pixels (marked -blob in hole): an island
    n_blobs = 0
    n_filled = 0
    g = 0  # hole marks: members of a hole get consecutive numbers from its ``base``
    first_open = kind.size  # the first open component (components >= it may be open)
    for c in range(kind.size - 1, 0, -1):
        if kind[c] == _FILLABLE:
            first_open = c
    seed = np.zeros((wp + 7) // 8 * 8, np.uint8)  # per column of a row: a hole may start there
    words = seed.view(np.uint64)
    u3 = np.uint64(3)
    for i0 in range(1, hp - 1):
        row0 = i0 * wp
        ja = max(lo[i0], 1)
        jb = min(hi[i0], wp - 2) + 1
        if ja >= jb:
            continue  # (no usable pixel)
        # branch-free: the reliable pixels off the cuts outside every component or in one that may be
        # open, in no hole found before (in rows above); only these can start a hole, the others (nearly
        # all of a face) are passed over a word (eight pixels) at a time
        for x in range(np.uint64(ja), np.uint64(jb)):  # unsigned: no negative-index checks
            q = np.uint64(row0) + x
            c = cf[q]
            seed[x] = np.uint8(1) if (((c <= 0) | (c >= first_open)) & (qf[q] != 255) & (nf[q] == 0)
                                      & (hole[q] == 0)) else np.uint8(0)
        # the seeds in order: the set bytes of each word, lowest first
        _clear_word_ends(seed, ja, jb)
        for wi in range(ja >> 3, (jb + 7) >> 3):
            w = words[wi]
            while w != 0:
                b = trailing_zeros(w) >> u3
                w &= ~(np.uint64(255) << (b << u3))
                p0 = row0 + wi * 8 + np.int64(b)
                if kind[cf[p0]] != _FILLABLE or hole[p0] != 0:  # (hole: in a hole found before)
                    continue
                # the hole: 4-connected reliable pixels outside every component (or in an open one), off the
                # phase cuts
                g += 1
                base = g
                hole[p0] = g
                members[0] = p0
                size = 1
                top = 0
                stack[top] = p0
                top += 1
                target = 0
                ok = True
                between = False  # touches anchored components of two surfaces (the face and a neck behind a shadow)
                while top > 0:
                    top -= 1
                    p = stack[top]
                    at = 4 * min(hole[p] - base, cap - 1)  # (the members beside each are noted; a hole too large
                    # is skipped)
                    for t in range(4):
                        q = p + 1 if t == 0 else (p - 1 if t == 1 else (p + wp if t == 2 else p - wp))
                        c = cf[q]
                        kq = -1
                        if kind[c] != _FILLABLE:
                            if target == 0:
                                target = c
                            if kind[c] != _ANCHORED or (c != target and not multi):
                                ok = False  # touches two components, or one without fringe order
                            elif c != target:
                                between = True
                        elif qf[q] != 255 and nf[q] == 0:
                            if hole[q] == 0:
                                g += 1
                                hole[q] = g
                                kq = size
                                if size < cap:
                                    members[size] = q
                                size += 1
                                stack[top] = q
                                top += 1
                            else:
                                kq = hole[q] - base
                                if not (0 <= kq < size and kq < cap and members[kq] == q):
                                    kq = -1  # (hole holds stale numbers outside the usable pixels)
                        nbr[at + t] = kq
                if not ok or target == 0 or size > max_hole or size > cap:
                    continue
                # is any member darker than min_dn (then the edges between members count as edges to darkness)?
                dark_members = False
                for k in range(size):
                    p = members[k]
                    dark_members |= (cf[p] == 0) & (af[p] < min_dn)
                # pieces: the members joined by the unwrapping's reliable edges, each ordered in its own frame;
                # on the way, what lies beside each member (other members, the anchored components) is noted
                # for the links
                for k in range(size):
                    piece[k] = -1
                n_pieces = 0
                for k0 in range(size):
                    if piece[k0] >= 0:
                        continue
                    pc = n_pieces
                    n_pieces += 1
                    state[pc] = _OPEN
                    witness[pc] = 1
                    n_dark[pc] = 0
                    n_open[pc] = 0
                    n_target[pc] = 0
                    n_reliable[pc] = 0
                    piece[k0] = pc
                    rel[k0] = 0
                    top = 0
                    stack[top] = k0
                    top += 1
                    while top > 0:
                        top -= 1
                        k = stack[top]
                        p = members[k]
                        rp = rel[k]
                        nb = 0
                        for t in range(4):
                            if t == 0:
                                q = p + 1
                                st = krf[p]
                            elif t == 1:
                                q = p - 1
                                st = krf[q]
                            elif t == 2:
                                q = p + wp
                                st = kdf[p]
                            else:
                                q = p - wp
                                st = kdf[q]
                            kq = nbr[4 * k + t]
                            if kq >= 0:
                                if st != _UNREL:
                                    oq = rp + (st if t == 0 or t == 2 else -st)
                                    if piece[kq] < 0:
                                        piece[kq] = pc
                                        rel[kq] = oq
                                        stack[top] = kq
                                        top += 1
                                    elif rel[kq] != oq:
                                        state[pc] = _REFUSED  # a residue inside the piece
                                        witness[pc] = 0
                                if dark_members and cf[q] == 0 and af[q] < min_dn:
                                    n_dark[pc] += 1
                                continue
                            c = cf[q]
                            if c == 0:
                                if af[q] < min_dn:
                                    n_dark[pc] += 1  # beside nothing (a silhouette): it may reach another surface
                                elif qf[q] == 255 and uf[q] != 0:
                                    # beside a usable pixel of a steep or broken phase: the piece may reach another
                                    # surface there, unless that pixel's blob is an island inside this hole and the
                                    # component (a crease, the line of the lips)
                                    if hole[q] == 0 and n_blobs < cap:
                                        n_blobs += 1
                                        enclosed[n_blobs] = _blob_enclosed(q, -n_blobs, hole, stack, top, cf, qf, uf,
                                                                           members, base, size, target, wp, max_blob)
                                    if hole[q] >= 0 or enclosed[-hole[q]] == 0:
                                        n_open[pc] += 1
                            elif kind[c] == _ANCHORED:
                                nb |= 1 << t
                        around[k] = nb
                # between two surfaces a piece beside a way out may span both (a reliable-looking path through
                # the dim crease under the jaw): it needs more links
                open_links = max(edge_links, between_links) if between else edge_links
                out_links = max(dark_links, between_links) if between else dark_links
                # links: every edge from a piece to the target or to another piece whose wrapped step is
                # small (and along rows not against the ordering); inside a piece such an edge must agree
                n_links = 0
                frame_t = frame[target]
                for k in range(size):
                    nb = around[k]
                    p = members[k]
                    a = piece[k]
                    rk = rel[k]
                    for t in range(4):
                        if nb & (1 << t):  # the target (or, with frame, another anchored one)
                            q = p + 1 if t == 0 else (p - 1 if t == 1 else (p + wp if t == 2 else p - wp))
                            s = _step_order(pf, p, q, max_jump, ordering, 1 if t == 0 else (-1 if t == 1 else 0))
                            if s != _UNREL:
                                link_a[n_links] = a
                                link_b[n_links] = _TARGET
                                n_target[a] += 1
                                # no jump, ordering or shading step (a shading step may be a depth step of a
                                # whole fringe: the jaw line over the neck)
                                st = krf[p] if t == 0 else (krf[q] if t == 1 else (kdf[p] if t == 2 else kdf[q]))
                                if st != _UNREL:
                                    n_reliable[a] += 1
                                link_d[n_links] = of[q] + frame[cf[q]] - frame_t - rk - s
                                n_links += 1
                        elif (t == 0 or t == 2) and nbr[4 * k + t] >= 0:  # each edge between members once
                            q = p + 1 if t == 0 else p + wp
                            s = _step_order(pf, p, q, max_jump, ordering, 1 if t == 0 else 0)
                            if s == _UNREL:
                                continue
                            kq = nbr[4 * k + t]
                            b = piece[kq]
                            if b == a:
                                if rel[kq] - rk != s:
                                    state[a] = _REFUSED
                                    witness[a] = 0
                                continue
                            link_a[n_links] = a
                            link_b[n_links] = b
                            link_d[n_links] = rel[kq] - rk - s
                            n_links += 1
                # a piece beside a way out without enough reliable links is refused (a doubtful place: the
                # pieces beside it need two sources)
                for pc in range(n_pieces):
                    if n_reliable[pc] < _reliable_needed(open_links, out_links, n_open[pc], n_dark[pc]):
                        state[pc] = _REFUSED
                if n_pieces == 1:
                    # one piece (most holes): its links all go to the target; the decision below comes to
                    # keeping it when it is open and has at least min_links links, all with one offset
                    keep = state[0] == _OPEN and n_links >= min_links
                    if keep:
                        value = link_d[0]
                        for e in range(1, n_links):
                            if link_d[e] != value:
                                keep = False
                                break
                        if keep:
                            state[0] = _KEPT
                            offset[0] = value
                else:
                    _decide_pieces(n_pieces, n_links, link_a, link_b, link_d, state, offset, sources, witness,
                                   n_target, min_links, strong_links, start, fill, csr_other, csr_d, queue, queued)
                for k in range(size):
                    if state[piece[k]] == _KEPT:
                        p = members[k]
                        cf[p] = target
                        of[p] = rel[k] + offset[piece[k]]
                        n_filled += 1
    return n_filled


@numba.njit(cache=True, nogil=True)
def _kinds(anchored, sizes, max_open):
    """(n_components + 1,) uint8 kind of each component in fill_holes: _ANCHORED, _FILLABLE (at most
    ``max_open`` pixels, and index 0: no component) or _BLOCKING."""
    kind = np.empty(anchored.size, np.uint8)
    for c in range(anchored.size):
        kind[c] = _ANCHORED if anchored[c] else (_FILLABLE if sizes[c] <= max_open else _BLOCKING)
    kind[0] = _FILLABLE
    return kind


def fill_holes(phi_pad: np.ndarray, avg_pad: np.ndarray, qbin_pad: np.ndarray, valid_pad: np.ndarray,
               kr_pad: np.ndarray, kd_pad: np.ndarray, near_pad: np.ndarray, comp_pad: np.ndarray, ord_pad: np.ndarray,
               anchored: np.ndarray, ordering: int, max_jump: float = 2.0, max_hole: int = 16000, max_open: int = 2000,
               min_links: int = 2, min_dn: float = 3.0, component_sizes: np.ndarray | None = None, scratch=None,
               row_lo: np.ndarray | None = None, row_hi: np.ndarray | None = None,
               offsets: np.ndarray | None = None, edge_links: int = 4, dark_links: int = 16,
               between_links: int = 32, strong_links: int = 16) -> int:
    """Give fringe orders to the usable pixels that the unwrapping left out inside an anchored component.

    A *hole* is a 4-connected set of reliable pixels (``qbin_pad`` != 255, the unwrapping's
    reliability buckets: usable and with a small phase curvature), away from the phase cuts
    (``near_pad`` != 0: they may see two surfaces), outside every component or in an *open* one: a
    component without fringe order (``anchored[c]`` False) of at most ``max_open`` pixels (the core
    regions that the shading edges of the lips leave). Only a hole that touches exactly one other
    component, an anchored one (or, with ``offsets``, only anchored ones), and has at most ``max_hole``
    pixels is filled: a hole that also touches a large component without order (the neck, where one
    side's order would be carried onto the other surface) is left alone.

    The hole is filled piece by piece, so that one doubtful edge no longer costs all of it. Its
    *pieces* are its pixels joined by the unwrapping's reliable edges (``kr_pad`` / ``kd_pad`` != 100:
    no jump, ordering or shading step), each ordered in its own frame. A *link* is an edge from a
    piece to the component or to another piece whose wrapped step is at most ``max_jump`` (along rows
    not against the ``ordering``); it gives the piece's order offset.

    * Refused outright: a piece with a residue, or with a small-step edge inside it that disagrees
      with its orders; a piece beside a *way out* that its reliable links don't outweigh. A way out
      is an edge to a pixel darker than ``min_dn`` in ``avg_pad`` (nothing there: a silhouette) or to
      a usable but unreliable pixel (``valid_pad`` set, ``qbin_pad`` 255: a steep or broken phase):
      there the piece may reach another surface (the neck behind the jaw line, one fringe off and
      invisible in the phase), and its links may agree on the wrong order. A *reliable link* is one
      to the anchored component(s) across an edge the unwrapping trusts (``kr_pad`` / ``kd_pad`` !=
      100: no shading step either, which is what separates the neck from the jaw). Such a piece is
      refused unless it has at least as many reliable links as edges to ways out, and at least
      ``dark_links`` (beside darkness) or ``edge_links`` (beside unreliable pixels); in a hole that
      touches anchored components of two surfaces (with ``offsets``: the face and a neck behind the
      chin's shadow), where a piece may span both through the dim crease under the jaw, at least
      ``between_links``. A mixed pixel or a thin strip along the silhouette has few reliable links, a
      piece of the surface is joined to the component along more of its border than it meets the way
      out. Unreliable pixels of an *island* are no way out: a 4-connected blob of at most 400 usable,
      unreliable pixels outside every component whose every neighbour is a pixel of the hole or of
      the anchored component (a crease, the line of the lips: no way to another surface through it).
    * Kept: a piece whose links to the component and to kept pieces, at least ``min_links`` of them,
      all give one offset; refused when they give two.
    * Checked: every link between kept pieces and the component must agree; the kept pieces around
      a refused piece without residue must imply one offset for it; a kept piece linked to a refused
      one (a doubtful place) must have had its offset from two sources (the component, kept pieces),
      or from at least ``strong_links`` links to the component, not from one neighbour alone. Where
      not, the kept pieces involved are refused and the rest is decided again.

    So the filled pixels agree with every small-step edge among them and to the component. Measured
    on the simulated faces (43 poses and frames of the tracker's subject, 30 under a projector gamma,
    78 more random poses): no wrong fringe order that the unwrapping did not already have, 1-5 % more
    of the lit pixels than the all-or-nothing filling; the islands of unreliable pixels another
    0-2.7 % (the lips at 950 mm, the far eye at a yaw); weighing the reliable links of the pieces
    beside ways out instead of refusing them all another 0.1-4 % (the cheek between the nose's shadow
    and the silhouette at a yaw of -30 deg: 93.9 -> 97.8 %, the jaw line, the far silhouette). What
    failed: counting every link (not only reliable ones) and no edges to ways out, with 2 links beside
    unreliable pixels (single mixed pixels at the jaw line one fringe off) or 8 beside darkness (a strip
    along the top of the head); ``between_links`` 8 or 12 (a 64-pixel piece with 12 reliable links,
    across the crease under the jaw). ``edge_links`` 2, ``dark_links`` 8 and ``between_links`` 16 still
    gave none. What this cannot see: a piece on another surface whose every link to the component and
    to its kept neighbours crosses a jump of a whole fringe (its links then agree on the wrong order),
    across edges that the unwrapping trusts, more of them than it has edges to ways out.

    Works in place on the decoder's padded scratch arrays: kept pixels get the component's label in
    ``comp_pad`` and their order in its frame in ``ord_pad``; nothing else changes. Returns the
    pixels filled. ``scratch``: None, or
    (hole (N,) int32, stack (N,) int32, members (>= max_hole + 1,) int32) work arrays with N = the
    padded pixel count (the decoder passes its own). ``row_lo`` / ``row_hi``: first and last usable
    column of each padded row (default: all). ``component_sizes``: (n_components + 1,) pixels per
    component (default: counted in ``comp_pad``; the decoder passes the unwrapping's). ``offsets``:
    None, or (n_components + 1,) int fringe-order offsets of the anchored components (absolute order =
    order + offsets[c]): then a hole may touch several anchored components, its links to each count
    in one frame, and it is filled in the frame of the first it meets (the decoder passes the link
    anchoring's, so that a hole between the face and a cheek anchored behind the nose's shadow is
    filled; the pieces linked to both sides must agree with both).
    """
    if max_hole < 1 or max_open < 0 or min_links < 1:
        raise DecodeError(f"max_hole, max_open, min_links: expected >= 1, >= 0, >= 1, got {max_hole}, {max_open}, "
                          f"{min_links}")
    if min(edge_links, dark_links, between_links, strong_links) < 1:
        raise DecodeError(f"edge_links, dark_links, between_links, strong_links: expected >= 1 each, got {edge_links}, "
                          f"{dark_links}, {between_links}, {strong_links}")
    shape = np.shape(phi_pad)
    for name, arr in (("avg_pad", avg_pad), ("qbin_pad", qbin_pad), ("valid_pad", valid_pad), ("kr_pad", kr_pad),
                      ("kd_pad", kd_pad), ("near_pad", near_pad), ("comp_pad", comp_pad), ("ord_pad", ord_pad)):
        if np.shape(arr) != shape or len(shape) != 2:
            raise DecodeError(f"{name}: expected a 2-D array of the shape of phi_pad {shape}, got {np.shape(arr)}")
    anchored = np.asarray(anchored, bool)
    if component_sizes is None:
        component_sizes = np.bincount(np.asarray(comp_pad).ravel().clip(0), minlength=anchored.size)
    sizes = np.asarray(component_sizes)
    if anchored.ndim != 1 or anchored.size == 0 or sizes.shape != anchored.shape:
        raise DecodeError(f"anchored, component_sizes: expected two (n_components + 1,) arrays, got shapes "
                          f"{anchored.shape} and {sizes.shape}")
    kind = _kinds(anchored, sizes, int(max_open))
    if offsets is None:
        frame = np.zeros(anchored.size, np.int64)
    else:
        frame = np.asarray(offsets, np.int64)
        if frame.shape != anchored.shape:
            raise DecodeError(f"offsets: expected an (n_components + 1,) = {anchored.shape} array, got shape "
                              f"{frame.shape}")
    n = phi_pad.size
    if scratch is None:
        scratch = (np.empty(n, np.int32), np.empty(n, np.int32), np.empty(max_hole + 1, np.int32))
    hole, stack, members = scratch
    hp, wp = phi_pad.shape
    if row_lo is None or row_hi is None:
        row_lo = np.zeros(hp, np.int64)
        row_hi = np.full(hp, wp - 1, np.int64)
    return int(_fill_holes(phi_pad, avg_pad, float(min_dn), qbin_pad, valid_pad, kr_pad, kd_pad, near_pad, comp_pad,
                           ord_pad, kind, float(max_jump), int(ordering), int(max_hole), int(min_links), hole, stack,
                           members, row_lo, row_hi, 400, frame, offsets is not None, int(edge_links),
                           int(dark_links), int(between_links), int(strong_links)))
