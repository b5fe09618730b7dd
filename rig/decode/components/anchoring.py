"""Fringe-order offsets of the components the marker does not reach, and their folding into one."""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from rig.decode.components._sweep import _SHADOW, _SURFACE, _evidence
from rig.decode.components.links import _enclosure, _links_of, _tally_kinds
from rig.decode.components.settings import AnchorSettings, _check
from rig.decode.errors import DecodeError

__all__ = ["ComponentAnchors", "anchor_components", "merge_anchored"]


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


def anchor_components(phi_pad: np.ndarray, mod_pad: np.ndarray, avg_pad: np.ndarray, valid_pad: np.ndarray,
                      comp_pad: np.ndarray, ord_pad: np.ndarray, n_components: int, anchor: int, anchor_offset: int,
                      ordering: int, shadow_side: int, settings: AnchorSettings = AnchorSettings(), *,
                      row_lo: np.ndarray | None = None, row_hi: np.ndarray | None = None) -> ComponentAnchors:
    """Fringe-order offsets of the components reachable from the anchored one (see :mod:`rig.decode.components`).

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
        accepted = _accepted_links(phi_pad, mod_pad, avg_pad, valid_pad, comp_pad, ord_pad, n, ordering, shadow_side,
                                   settings, row_lo, row_hi)
        _propagate(accepted, anchor, anchor_offset, offsets, anchored, votes, dissent, residual, via)
    via[~anchored] = -1
    return ComponentAnchors(offsets=offsets, anchored=anchored, n_anchored=int(anchored.sum()), votes=votes,
                            dissent=dissent, residual=residual, via=via)


def _accepted_links(phi_pad, mod_pad, avg_pad, valid_pad, comp_pad, ord_pad, n, ordering, shadow_side, settings,
                    row_lo, row_hi) -> dict[tuple[int, int], tuple[int, int, float, float, int]]:
    """The links between components that :func:`anchor_components` accepts: per unordered pair (low,
    high), (offset k_high - k_low, votes, runner-up votes over votes, median residual, kind of
    evidence), from the evidence sweep's estimates and the components' exits."""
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
                      int(settings.min_shadow_px), bool(settings.use_columns), row_lo, row_hi, ea, eb, ee, ek, xf, xt)
    enclosure = _enclosure(xf[:mx], xt[:mx], n)
    # per unordered pair and kind of evidence, as pair_links gives them (one kernel call for both)
    counts, ints, meds = _tally_kinds(ea[:m], eb[:m], ee[:m], ek[:m], float(settings.tolerance))
    by_shadow, by_surface = (_links_of(ints[want, :, :counts[want]], meds[want, :counts[want]])
                             for want in (_SHADOW, _SURFACE))
    accepted = {}
    for pair in set(by_shadow) | set(by_surface):
        lo, hi = pair
        sh = by_shadow.get(pair)
        su = by_surface.get(pair)
        enclosed = max(enclosure[lo, hi], enclosure[hi, lo]) >= settings.min_enclosure
        sh_ok = sh is not None and _clear(sh, settings.min_shadow_votes, settings)
        su_ok = su is not None and enclosed and _clear(su, settings.min_votes, settings)
        if su_ok and sh is not None and sh[1] and sh[0] != su[0]:
            continue  # the two kinds of evidence disagree
        if su_ok:
            accepted[pair] = (su[0], su[1], su[2] / su[1], su[3], _SURFACE)
        elif sh_ok:
            accepted[pair] = (sh[0], sh[1], sh[2] / sh[1], sh[3], _SHADOW)
    return accepted


def _clear(link: tuple[int, int, int, float, int], min_votes: int, settings: AnchorSettings) -> bool:
    """Whether a pair's votes (:func:`pair_links`' tuple) are clear: at least ``min_votes``, little dissent,
    estimates close to the winner."""
    k, nv, runner, med, _ = link
    return nv >= min_votes and runner <= settings.max_dissent * nv and med <= settings.tolerance / 2


def _propagate(accepted, anchor, anchor_offset, offsets, anchored, votes, dissent, residual, via) -> None:
    """Propagate the offsets from the ``anchor`` component through the ``accepted`` links (breadth
    first), into ``offsets``, ``anchored`` and each component's ``votes``, ``dissent``, ``residual`` and
    ``via`` of the link that anchored it; if two accepted links disagree anywhere (a loop whose offsets
    don't add up), none is trusted and only the anchor stays anchored."""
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
