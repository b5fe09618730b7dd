"""Stage 2 of the unwrapping: the core regions, joined by a raster union-find that carries the
fringe-order offsets between provisional labels, their roots, and the final components by size.
"""

from __future__ import annotations

import numba
import numpy as np

from rig.decode.unwrap._codes import _INVALID, _UNREL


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
            if has_l and has_u:  # the orders from the left and from above must agree
                op = order[p - one] + kl
                ou = order[p - uwp] + ku
                if lu == ll:
                    agrees = ou == op
                else:
                    if lu != pair_u or ll != pair_l:
                        ru, du = _find(parent, offs, lu)
                        rl, dl = _find(parent, offs, ll)
                        pair_u, pair_l = lu, ll
                    agrees = ru != rl or ou + du == op + dl
                    if ru != rl:  # two trees: joined, with the offset between their frames
                        parent[ru] = rl
                        offs[ru] = op + dl - ou - du
                        pair_u = -1  # the forest changed
                if not agrees:
                    n_rej += 1
                    rest[n_rest] = p
                    n_rest += 1
                    continue
                lab[p] = ll
                order[p] = op
                label_size[ll] += 1
            elif has_l:
                lab[p] = ll
                order[p] = order[p - one] + kl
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
