"""The last steps of the unwrapping: final components and orders, the open-border erosion, and the
unpadded result.
"""

from __future__ import annotations

import numba
import numpy as np

from rig.decode.unwrap._codes import _INVALID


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
