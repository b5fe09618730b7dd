"""The fringe orders of the anchored components checked against every cross of the marker.

Once a component has a fringe order, its pixels' absolute phases say which projector
pixel each one sees: so the order predicts where every cross of the pattern's marker
lands on it. Each cross whose predicted footprint the component shows whole (both arms,
enough pixels around) is a test: with the right order the fringe modulation ``B / A``
drops inside the footprint by the marker's contrast; with an order a fringe off the
footprint holds no cross and the ratio stays near 1. :func:`cross_evidence` scores every
(component, cross) pair in one pass over the image, with the footprint shape test of the
marker search (:mod:`rig.decode.marker`: inside and around the footprint, each arm on
its own, the projector's gamma in the expected ratios).

A component with a cross *absent* where its order puts one has a wrong order somewhere:
the unwrapping joined two surfaces across a depth step of a whole number of fringes, or
a link or a cross gave it the wrong offset. Its crosses *confirmed* elsewhere say which
part is right.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from rig.decode._kernels import project_distorted
from rig.decode.components import ComponentAnchors
from rig.decode.errors import DecodeError
from rig.decode.marker import VIA_CROSS, MarkerSearch, expected_cross_ratios
from rig.decode.marker._candidates import _carried_phase
from rig.patterns import Orientation

__all__ = ["CrossEvidence", "cross_evidence", "cross_lookup", "Contradiction", "Verification", "verify_anchors"]

#: phase bins of the footprint statistics (as the marker search's)
_N_BINS = 24
#: fewest pixels of each arm, inside pixels and ring pixels of a testable footprint
_MIN_ARM, _MIN_IN, _MIN_OUT = 6, 8, 20
#: a footprint scoring at most this is a cross absent (0: no drop at all, 1: the marker's drop)
ABSENT_SCORE = 0.3


class CrossEvidence(NamedTuple):
    """What the crosses say of each component's fringe order.

    Attributes
    ----------
    score : (n_components + 1, n_crosses) float64, the footprint score of each cross on each
        component (NaN where the component doesn't show it whole)
    pixel : (n_components + 1, n_crosses, 2) float64, mean camera pixel (x, y) of each footprint
    confirmed : (n_components + 1,) int64, crosses scoring at least the search's ``min_score``
    absent : (n_components + 1,) int64, crosses scoring at most :data:`ABSENT_SCORE`
    """

    score: np.ndarray
    pixel: np.ndarray
    confirmed: np.ndarray
    absent: np.ndarray


def cross_lookup(search: MarkerSearch, projector_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``(grid, centres)``: (H_p, W_p) int16, the cross whose test box (the footprint and its ring)
    holds each projector pixel (-1: none; the crosses stand apart, so at most one), and the (K, 2)
    centres (u, v), the main cross first."""
    w, h = projector_size
    centres = np.array([search.center] + [c.center for c in search.extra], np.float64)
    if len(centres) > np.iinfo(np.int16).max:
        raise DecodeError(f"spec.marker: expected at most {np.iinfo(np.int16).max} crosses, got {len(centres)}")
    grid = np.full((h, w), -1, np.int16)
    box = _box(search.arm_length / 2)
    for k, (u, v) in enumerate(centres):
        u0, u1 = max(0, math.floor(u - box)), min(w - 1, math.ceil(u + box))
        v0, v1 = max(0, math.floor(v - box)), min(h - 1, math.ceil(v + box))
        grid[v0:v1 + 1, u0:u1 + 1] = k
    return grid, centres


def _box(half_len: float) -> float:
    return half_len + 8.0


@numba.njit(inline="always", cache=True, nogil=True)
def _classify(du, dv, half_len, half_wid):
    """1 inside the cross (away from its edges), 2 in its ring, 0 on its edges; the margins of
    :func:`rig.decode.marker._footprint_ratio` (a camera pixel spans ~1 projector column, ~2 rows)."""
    if (du <= half_wid - 1.0 and dv <= half_len - 1.5) or (dv <= half_wid - 1.5 and du <= half_len - 1.0):
        return 1
    if (du <= half_wid + 2.5 and dv <= half_len + 3.5) or (dv <= half_wid + 3.5 and du <= half_len + 2.5):
        return 0
    return 2


@numba.njit(cache=True, nogil=True)
def _tally(phi_pad, mod_pad, avg_pad, comp_pad, ord_pad, carry_pad, identity, offsets, anchored, table, pitch,
           vertical, rot, trans, matrix, distortion, grid, centres, half_len, half_wid, sums, hist_in, hist_out):
    """One pass over the anchored components' pixels (and the ``carry_pad`` pixels, with the phase of
    the nearest component pixel along the fringes, as the marker search carries it; ``identity``:
    ``arange(n_components + 1)``, int32): for each (component, cross), in ``sums`` (.., 10): 0/1 the sum and count of
    B/A inside, 2/3 in the ring, 4/5 and 6/7 inside each arm (horizontal with the centre, vertical),
    8/9 the sums of the inside pixels' x and y; the phase bins of the inside (per arm) and ring
    pixels in ``hist_in`` / ``hist_out``."""
    hp, wp = phi_pad.shape
    gh, gw = grid.shape
    nb = hist_out.shape[2]
    two_pi = 2.0 * math.pi
    for i in range(1, hp - 1):
        tab = table[i - 1]
        for j in range(1, wp - 1):
            if avg_pad[i, j] <= 0:
                continue
            c = comp_pad[i, j]
            if c > 0:
                phase = phi_pad[i, j] + two_pi * (ord_pad[i, j] + offsets[c])
            elif carry_pad[i, j]:
                phase, c = _carried_phase(i, j, -1, 0, phi_pad, comp_pad, ord_pad, identity, offsets, vertical)
            else:
                continue
            if c <= 0 or c >= anchored.size or not anchored[c]:
                continue
            coord = phase * pitch / two_pi
            row = tab[j - 1]
            if row[6] == 0:
                continue
            t = (coord - row[5]) * row[6]
            if abs(t) > 1.0:
                continue
            z = (1 + row[4] * t) / (row[0] + t * (row[1] + t * (row[2] + t * row[3])))
            if not (z > 0):
                continue
            u, v, _ = project_distorted(z * row[7], z * row[8], z, rot, trans, matrix, distortion)
            if vertical:
                u = coord
            else:
                v = coord
            iu = int(math.floor(u + 0.5))
            iv = int(math.floor(v + 0.5))
            if iu < 0 or iv < 0 or iu >= gw or iv >= gh:
                continue
            k = grid[iv, iu]
            if k < 0:
                continue
            du = abs(u - centres[k, 0])
            dv = abs(v - centres[k, 1])
            where = _classify(du, dv, half_len, half_wid)
            if where == 0:
                continue
            ratio = mod_pad[i, j] / avg_pad[i, j]
            wrapped = phase - two_pi * math.floor(phase / two_pi + 0.5)
            b = min(max(int((wrapped + math.pi) * (nb / two_pi)), 0), nb - 1)
            s = sums[c, k]
            if where == 1:
                arm = 1 if dv > half_wid else 0
                s[0] += ratio
                s[1] += 1.0
                s[4 + 2 * arm] += ratio
                s[5 + 2 * arm] += 1.0
                s[8] += j - 1
                s[9] += i - 1
                hist_in[c, k, arm, b] += 1.0
            else:
                s[2] += ratio
                s[3] += 1.0
                hist_out[c, k, b] += 1.0


def _expected(hist_in, hist_out, mean_out, gamma, search) -> np.ndarray:
    """(3, 2) ``(r0, rm)`` of the whole cross and of each arm (:func:`rig.decode.marker.expected_cross_ratios`;
    1 and the contrast for a linear projector)."""
    if gamma == 1.0:
        return np.tile([1.0, float(search.contrast)], (3, 1))
    return expected_cross_ratios(np.concatenate([hist_in.sum(axis=0)[None], hist_in]), hist_out, mean_out, gamma,
                                 search)


def cross_evidence(search: MarkerSearch, table: np.ndarray, phi_pad: np.ndarray, mod_pad: np.ndarray,
                   avg_pad: np.ndarray, comp_pad: np.ndarray, ord_pad: np.ndarray, offsets: np.ndarray,
                   anchored: np.ndarray, gamma: float, lookup: tuple[np.ndarray, np.ndarray],
                   carry_pad: np.ndarray | None = None) -> CrossEvidence:
    """Score every cross on every anchored component at the place its fringe order puts the cross.

    Parameters
    ----------
    search : MarkerSearch of the decoder (the crosses, the projector, the expected ratios)
    table : (H, W, 9) float32, the decoder's phase-to-depth table
    phi_pad, mod_pad, avg_pad : (H+2, W+2) float32, padded wrapped phase (rad), ``B`` and ``A`` (DN)
    comp_pad, ord_pad : (H+2, W+2) int32, component of each pixel (0: none) and its fringe order in the
        component's frame
    offsets : (n_components + 1,) int, absolute phase = relative phase + 2 pi * offsets[c]
    anchored : (n_components + 1,) bool, the components to test
    gamma : float, the projector gamma the main cross was found with
    lookup : :func:`cross_lookup` of the search
    carry_pad : (H+2, W+2) uint8 or None, usable pixels off every component that count for the
        component nearest along the fringes, with its phase carried (the crosses themselves, which the
        unwrapping cuts out of their surface when a projector gamma darkens them; as the marker search)

    Returns
    -------
    CrossEvidence
    """
    n = len(anchored) - 1
    grid, centres = lookup
    k = len(centres)
    sums = np.zeros((n + 1, k, 10))
    hist_in = np.zeros((n + 1, k, 2, _N_BINS))
    hist_out = np.zeros((n + 1, k, _N_BINS))
    if carry_pad is None:
        carry_pad = np.zeros(np.shape(comp_pad), np.uint8)
    _tally(phi_pad, mod_pad, avg_pad, comp_pad, ord_pad, carry_pad, np.arange(n + 1, dtype=np.int32),
           np.asarray(offsets, np.int32),
           np.asarray(anchored, np.bool_), table, float(search.pitch), search.orientation is Orientation.vertical,
           search.R, np.asarray(search.T, np.float64).reshape(3), search.projector_matrix,
           search.projector_distortion, grid, centres, search.arm_length / 2, search.arm_width / 2,
           sums, hist_in, hist_out)
    score = np.full((n + 1, k), np.nan)
    pixel = np.full((n + 1, k, 2), np.nan)
    testable = (sums[..., 1] >= _MIN_IN) & (sums[..., 3] >= _MIN_OUT) & \
        (np.minimum(sums[..., 5], sums[..., 7]) >= _MIN_ARM)
    for c, kk in zip(*np.nonzero(testable)):
        s = sums[c, kk]
        mean_out = s[2] / s[3]
        if not mean_out > 0:
            continue
        (r0, rm), *arms = _expected(hist_in[c, kk], hist_out[c, kk], mean_out, gamma, search)
        if not r0 - rm > 1e-3:
            continue
        best = (r0 - s[0] / s[1] / mean_out) / (r0 - rm)
        for arm, (a0, am) in enumerate(arms):  # a cross darkens both its arms: each must dip on its own
            if a0 - am > 1e-3:
                best = min(best, (a0 - s[4 + 2 * arm] / s[5 + 2 * arm] / mean_out) / (a0 - am))
        score[c, kk] = best
        pixel[c, kk] = (s[8] / s[1], s[9] / s[1])
    with np.errstate(invalid="ignore"):
        confirmed = (score >= search.min_score).sum(axis=1)
        absent = (score <= ABSENT_SCORE).sum(axis=1)
    return CrossEvidence(score, pixel, confirmed.astype(np.int64), absent.astype(np.int64))


class Contradiction(NamedTuple):
    """One anchored component whose fringe order a cross contradicts.

    Attributes
    ----------
    component : int, its label
    pixels : int, its size, px
    centre : (x, y) float, its mean pixel (the decoder's working frame)
    absent, confirmed : int, crosses absent where its order puts them, and confirmed
    left_out : int, pixels left out (all of them, or those off the part the confirmed crosses hold)
    """

    component: int
    pixels: int
    centre: tuple[float, float]
    absent: int
    confirmed: int
    left_out: int


class Verification(NamedTuple):
    """The anchored components after the crosses' check (:func:`verify_anchors`).

    Attributes
    ----------
    anchors : ComponentAnchors, the components whose order the crosses contradict taken out
        (``anchored`` False), or cut down to the parts the crosses confirm
    evidence : CrossEvidence of the components as they were anchored
    contradicted : tuple of Contradiction, the components left out whole (``left_out == pixels``:
        crosses absent where their order puts them, and none confirmed, or no stricter unwrapping that
        parts them) or cut down (crosses confirmed on a part, absent on another)
    refused : (n_components + 1,) bool, the components left out whole
    cut_pad : (H+2, W+2) bool, the pixels cut off the components cut down (now of no component)
    """

    anchors: ComponentAnchors
    evidence: CrossEvidence
    contradicted: tuple[Contradiction, ...]
    refused: np.ndarray
    cut_pad: np.ndarray


def verify_anchors(search: MarkerSearch, table: np.ndarray, phi_pad: np.ndarray, mod_pad: np.ndarray,
                   avg_pad: np.ndarray, valid_pad: np.ndarray, comp_pad: np.ndarray, ord_pad: np.ndarray,
                   anchors: ComponentAnchors, gamma: float, lookup: tuple[np.ndarray, np.ndarray],
                   reunwrap) -> Verification:
    """Check every anchored component against the crosses its fringe order puts on it.

    A component on which some cross is absent where its order puts one, and none confirmed, is
    left out. One with crosses confirmed on one part and absent on another holds two surfaces
    joined with a wrong relative order (a depth step of a whole number of fringes the unwrapping
    could not see): it is unwrapped again alone, with stricter thresholds (``reunwrap(mask_pad,
    level)`` -> (labels_pad, orders_pad), for levels 0, 1, ... until it returns None), until no
    piece holds both a confirmed and an absent cross, and every absent one lies on a piece; the
    pieces that hold confirmed crosses stay, in the component's frame, and the rest of it is left
    out. When no level separates them, the absent crosses lie on one smooth surface with the
    confirmed ones: the component is kept when more are confirmed than absent (``left_out`` 0,
    named all the same) and left out whole otherwise. A component whose order came from a further
    cross (``via`` :data:`rig.decode.marker.VIA_CROSS`) that is not confirmed at the place that
    order puts it (not seen whole there) is left out too: nothing confirms it.

    ``valid_pad`` ((H+2, W+2) uint8): the usable pixels; those off every component count with the
    phase carried from the nearest component along the fringes (``carry_pad`` of
    :func:`cross_evidence`). ``comp_pad`` (and the pixels it labels) is modified in place; see
    :func:`cross_evidence` for the other parameters.
    """
    carry = ((valid_pad != 0) & (comp_pad == 0)).view(np.uint8)
    labelled = comp_pad > 0
    evidence = cross_evidence(search, table, phi_pad, mod_pad, avg_pad, comp_pad, ord_pad, anchors.offsets,
                              anchors.anchored, gamma, lookup, carry)
    anchored = anchors.anchored.copy()
    contradicted = []
    for c in np.flatnonzero(anchored & (evidence.absent > 0)):
        rows, cols = np.nonzero(comp_pad == c)
        size = int(rows.size)
        left_out = size
        if evidence.confirmed[c] > 0:
            left_out = _cut_down(int(c), evidence, search, table, phi_pad, mod_pad, avg_pad, carry, comp_pad,
                                 ord_pad, anchors, gamma, lookup, reunwrap)
        if left_out < 0 and evidence.confirmed[c] > evidence.absent[c]:
            # no stricter unwrapping parts them: the absent crosses lie on one smooth surface with more
            # confirmed ones, a cross hidden there (motion, a crease), not a wrong order; kept, and named
            left_out = 0
        elif left_out < 0 or left_out == size:
            anchored[c] = False
            left_out = size
        centre = (float(cols.mean()) - 1.0, float(rows.mean()) - 1.0) if size else (math.nan, math.nan)
        contradicted.append(Contradiction(int(c), size, centre, int(evidence.absent[c]), int(evidence.confirmed[c]),
                                          left_out))
    # a further cross that gave a component its order but is not seen whole at the place that order
    # puts it: the anchor rests on part of a footprint, and nothing confirms it
    for c in np.flatnonzero(anchored & (anchors.via == VIA_CROSS) & (evidence.confirmed == 0)):
        rows, cols = np.nonzero(comp_pad == c)
        centre = (float(cols.mean()) - 1.0, float(rows.mean()) - 1.0) if rows.size else (math.nan, math.nan)
        anchored[c] = False
        contradicted.append(Contradiction(int(c), int(rows.size), centre, int(evidence.absent[c]), 0, int(rows.size)))
    offsets = np.where(anchored, anchors.offsets, 0).astype(anchors.offsets.dtype)
    out = anchors._replace(anchored=anchored, offsets=offsets, n_anchored=int(anchored.sum()),
                           via=np.where(anchored, anchors.via, -1).astype(anchors.via.dtype))
    return Verification(out, evidence, tuple(contradicted), anchors.anchored & ~anchored, labelled & (comp_pad == 0))


def _label_near(labels: np.ndarray, x: float, y: float, r: int = 3) -> int:
    """The most common non-zero label of ``labels`` (padded) within ``r`` pixels of camera pixel (x, y)."""
    i, j = int(round(y)) + 1, int(round(x)) + 1
    win = labels[max(i - r, 0):i + r + 1, max(j - r, 0):j + r + 1]
    win = win[win > 0]
    if win.size == 0:
        return 0
    values, counts = np.unique(win, return_counts=True)
    return int(values[counts.argmax()])


def _cut_down(c: int, evidence: CrossEvidence, search, table, phi_pad, mod_pad, avg_pad, carry, comp_pad, ord_pad,
              anchors, gamma, lookup, reunwrap) -> int:
    """Cut component ``c`` down to its pieces that hold confirmed crosses, once a stricter unwrapping
    puts the absent crosses on pieces of their own (see :func:`verify_anchors`): the pixels left out,
    or -1 when no level parts them."""
    score = evidence.score[c]
    good = [evidence.pixel[c, k] for k in np.flatnonzero(score >= search.min_score)]
    bad = [evidence.pixel[c, k] for k in np.flatnonzero(score <= ABSENT_SCORE)]
    mask = comp_pad == c
    level = 0
    while True:
        pieces = reunwrap(mask, level)
        if pieces is None:
            return -1
        level += 1
        labels, orders = pieces
        g = {_label_near(labels, x, y) for x, y in good} - {0}
        b = {_label_near(labels, x, y) for x, y in bad}
        if not g or 0 in b or g & b:  # an absent cross on no piece, or on a confirmed one: not parted
            continue
        keep = np.zeros(mask.shape, bool)
        for piece in g:
            inside = mask & (labels == piece)
            shift = ord_pad[inside] - orders[inside]  # one constant where both unwrappings agree
            values, counts = np.unique(shift, return_counts=True)
            keep |= inside & (ord_pad - orders == values[counts.argmax()])
        comp_pad[mask & ~keep] = 0
        check = np.zeros_like(anchors.anchored)
        check[c] = True
        again = cross_evidence(search, table, phi_pad, mod_pad, avg_pad, comp_pad, ord_pad, anchors.offsets, check,
                               gamma, lookup, carry)
        if again.absent[c] == 0:
            return int((mask & ~keep).sum())
        comp_pad[mask] = c  # not yet: back to the whole component, a stricter level
