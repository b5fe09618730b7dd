"""The votes of the estimates per pair of components, and the enclosure of one component by another."""

from __future__ import annotations

import math

import numba
import numpy as np

from rig.decode.components.settings import AnchorSettings

__all__ = ["pair_links"]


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
               kinds: np.ndarray | None = None,
               kind: int = 0) -> dict[tuple[int, int], tuple[int, int, int, float, int]]:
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
