"""Dilations of the cut pixels: the core regions' margin and the pixels dropped beside phase cuts."""

from __future__ import annotations

import functools

import cv2
import numba
import numpy as np


def _manhattan_dilate(src: np.ndarray, r: int, dst: np.ndarray) -> np.ndarray:
    """``dst`` = ``src`` (uint8) dilated by the diamond of the pixels within Manhattan distance ``r``
    (> 0), nothing from outside the image: ``r`` passes of the 3x3 cross (the diamond is their
    Minkowski sum, and OpenCV makes the small passes faster than one pass of the diamond)."""
    return cv2.dilate(src, _cross(), dst=dst, iterations=r, borderType=cv2.BORDER_CONSTANT, borderValue=0)


@functools.cache
def _cross() -> np.ndarray:
    """The 3x3 cross structuring element (uint8), built once."""
    return cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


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
