"""Finding a cross: the main one (:func:`find_marker`), further ones on single components
(:func:`find_component_markers`), and a further one in the main one's place (:func:`find_further_marker`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from rig.decode.errors import DecodeError
from rig.decode.marker._candidates import _centre_ratios, _curve_candidates, _on_further_curves
from rig.decode.marker._footprint import Projection, Unwrapped, _footprint_ratios
from rig.decode.marker._response import GAMMA_RANGE, expected_cross_ratios
from rig.decode.marker._search import _N_PHASE_BINS, CrossCurve, MarkerSearch
from rig.decode.triangulate import PhaseToDepth
from rig.patterns import Orientation


class MarkerResult(NamedTuple):
    """Outcome of the marker search.

    Attributes
    ----------
    found : bool
    pixel : (x, y) float camera pixel of the marker centre (distorted image), NaN when not found
    score : float, ``(1 - ratio) / (1 - contrast)`` of the best hypothesis (1: a perfect cross;
        0: no drop of the modulation ratio); NaN when there was no candidate
    ratio : float, measured ``B/A`` inside the footprint over ``B/A`` around it
    fringe_offset : int, ``k``: absolute phase = unwrapped phase + 2 pi k, for ``component``
    component : int, the unwrap component the marker lies on (0 when not found)
    n_candidates : int, hypotheses tested
    runner_up_score : float, score of the second-best hypothesis (NaN if none)
    reason : str, empty when found, otherwise why not
    expected_ratio : float, the ratio the marker would give at the best hypothesis (see
        :func:`expected_marker_ratios`); NaN when nothing was tested
    gamma : float, the projector gamma of that expectation (the calibration's, or the best fit
        of :data:`GAMMA_RANGE` when it has none); NaN when nothing was tested
    """

    found: bool
    pixel: tuple[float, float]
    score: float
    ratio: float
    fringe_offset: int
    component: int
    n_candidates: int
    runner_up_score: float
    reason: str
    expected_ratio: float = math.nan
    gamma: float = math.nan

    @classmethod
    def not_found(cls, reason: str, n_candidates: int = 0) -> "MarkerResult":
        """No marker, for ``reason``, after testing ``n_candidates`` hypotheses (none scored)."""
        return cls(False, (math.nan, math.nan), math.nan, math.nan, 0, 0, n_candidates, math.nan, reason)

_N_TESTED = 4
#: fewest inside pixels a tested hypothesis needs, as a share of the most any tested one has
_MIN_INSIDE_SHARE = 0.25
#: pixels each arm of the cross needs inside a hypothesis's footprint for it to be tested
_MIN_ARM_PIXELS = 6

def find_marker(search: MarkerSearch, phase_to_depth: PhaseToDepth, phi_pad: np.ndarray, mod_pad: np.ndarray,
                avg_pad: np.ndarray, lab_pad: np.ndarray, ord_pad: np.ndarray, comp_of: np.ndarray,
                total_off: np.ndarray, valid_pad: np.ndarray | None = None) -> MarkerResult:
    """Search the marker on the unwrapped components (padded decoder arrays; see the module docstring).

    ``valid_pad`` ((H+2, W+2), non-zero where the fringes are usable; None: only the components'
    pixels) lets the footprint test use the pixels the unwrapper cut off the component (the cross,
    under a projector gamma). The expected ratio comes from ``search.projector_gamma``; when that is
    None (``projector_gamma="search"``, the default for a calibration without a gamma), each gamma
    of :data:`GAMMA_RANGE` is tried and the one whose marker best explains the darkest footprint
    is kept (the runner-up is judged with the same gamma).
    """
    if valid_pad is None:
        valid_pad = np.zeros(lab_pad.shape, np.uint8)
    main = CrossCurve(search.center, search.marker_phase, search.curve, search.curve_depth, search.half_extent)
    return _find_cross(search, main, phase_to_depth, phi_pad, mod_pad, avg_pad, lab_pad, ord_pad, comp_of, total_off,
                       valid_pad, None, 0)

def _find_cross(search: MarkerSearch, cross: CrossCurve, phase_to_depth: PhaseToDepth, phi_pad, mod_pad, avg_pad,
                lab_pad, ord_pad, comp_of, total_off, valid_pad, gammas, only: int) -> MarkerResult:
    """One cross searched along its curve (see :func:`find_marker`); ``only`` > 0: only the
    hypotheses of that component. ``gammas`` None: the search's gamma (or the search over
    :data:`GAMMA_RANGE`), else the gammas to try."""
    cap = 256
    pos = np.empty((cap, 2), np.float64)
    comps = np.empty(cap, np.int64)
    ks = np.empty(cap, np.int64)
    samples = np.empty(cap, np.int64)
    vertical = search.orientation is Orientation.vertical
    n = _curve_candidates(cross.curve, phi_pad, lab_pad, ord_pad, comp_of, total_off, cross.marker_phase,
                          pos, comps, ks, samples, valid_pad, vertical, int(only))
    if n == 0:
        return MarkerResult.not_found("no unwrapped pixel along the marker's epipolar curve crosses the marker phase")
    # window size: the fronto-parallel box at the crossing's depth, enlarged for tilted surfaces
    idx = samples[:n]
    half = cross.half_extent[idx] * 1.6 + 4.0
    ratios = np.full(n, np.nan)
    # prescreen: the cross's centre darkens B/A at every pose; test the full footprint of the
    # few candidates whose centre is darkest relative to their surroundings
    pre = _centre_ratios(pos, half, comps, n, mod_pad, avg_pad, lab_pad, comp_of, valid_pad)
    tested = np.argsort(np.where(np.isfinite(pre), pre, np.inf))[:_N_TESTED]
    nb = _N_PHASE_BINS
    n_tested = tested.size
    hist_in = np.zeros((n_tested, 2, nb))
    hist_out = np.zeros((n_tested, nb))
    arm_sum = np.zeros((n_tested, 2))
    means = np.empty((n_tested, 2))
    counts = np.empty((n_tested, 2), np.int64)
    unwrapped = Unwrapped(phi_pad, mod_pad, avg_pad, valid_pad, lab_pad, ord_pad, comp_of, total_off)
    projection = Projection(phase_to_depth.table, search.pitch, vertical, search.projector_matrix,
                            search.projector_distortion, search.R, search.T)
    shape = (float(cross.center[0]), float(cross.center[1]), search.arm_length / 2, search.arm_width / 2)
    _footprint_ratios(tuple(unwrapped), tuple(projection), shape, pos, half, comps, ks, tested, only > 0, hist_in,
                      hist_out, arm_sum, means, counts)  # (plain tuples: see Unwrapped)
    measured = []  # (candidate, hist_in, hist_out, mean_out, arm_sum, n_in)
    for t, c in enumerate(tested):
        (mean_in, mean_out), (n_in, n_out) = means[t], counts[t]
        if n_in >= 8 and n_out >= 20 and mean_out > 0:
            ratios[c] = mean_in / mean_out
            measured.append((int(c), hist_in[t], hist_out[t], float(mean_out), arm_sum[t], int(n_in)))
    # a hypothesis whose footprint holds a small fraction of the inside pixels the others see is
    # weak evidence (a wrong one at the edge of the true cross can dip on a few of its pixels)
    if measured:
        most = max(t[5] for t in measured)
        measured = [t[:5] for t in measured if t[5] >= _MIN_INSIDE_SHARE * most]
    if not measured:
        return MarkerResult.not_found(f"none of the {n} candidate positions has enough unwrapped pixels around it "
                                      "to test", n)
    if gammas is not None:
        return _decide(search, _best_gamma(search, tuple(gammas), measured, ratios, n), pos, ks, comps, ratios, n)
    if search.projector_gamma is not None:
        return _decide(search, _best_gamma(search, (search.projector_gamma,), measured, ratios, n), pos, ks, comps,
                       ratios, n)
    # gamma unknown: a linear projector first (one gamma to score, the common case), then the range
    found = _decide(search, _best_gamma(search, (1.0,), measured, ratios, n), pos, ks, comps, ratios, n)
    if found.found:
        return found
    return _decide(search, _best_gamma(search, GAMMA_RANGE, measured, ratios, n), pos, ks, comps, ratios, n)

def _best_gamma(search: MarkerSearch, gammas, measured, ratios: np.ndarray, n: int):
    """(gamma, scores (n,), expected ratios (n,)) of the gamma whose marker explains the best hypothesis best."""
    # per gamma: every measured hypothesis's score (r0 - ratio) / (r0 - rm): 0 without the marker, 1 with it
    trials = []
    for g in gammas:
        sc = np.full(n, -np.inf)
        expected = np.full(n, np.nan)
        for c, h_in, h_out, m_out, arms in measured:
            if min(h_in[0].sum(), h_in[1].sum()) < _MIN_ARM_PIXELS:
                continue  # both arms of the cross must be seen (a single dark streak is no cross)
            (r0, rm), *arm_ratios = expected_cross_ratios(np.concatenate([h_in.sum(axis=0)[None], h_in]), h_out,
                                                          m_out, g, search)
            if not r0 - rm > 1e-3:
                continue
            sc[c] = (r0 - ratios[c]) / (r0 - rm)
            expected[c] = rm
            # a cross darkens both its arms: each must dip on its own
            for arm, (a0, am) in enumerate(arm_ratios):
                n_arm = h_in[arm].sum()
                if a0 - am > 1e-3:
                    sc[c] = min(sc[c], (a0 - arms[arm] / n_arm / m_out) / (a0 - am))
        trials.append((g, sc, expected))
    # the gamma whose marker explains the best hypothesis best (its score nearest 1)
    return min(trials, key=lambda t: abs(float(np.max(t[1])) - 1.0))

def _decide(search: MarkerSearch, trial, pos: np.ndarray, ks: np.ndarray, comps: np.ndarray, ratios: np.ndarray,
            n: int) -> MarkerResult:
    """The marker found, or not and why, from the scores of one gamma."""
    g, scores, expected = trial
    order = np.argsort(-scores)
    best = int(order[0])
    runner = float(scores[order[1]]) if n > 1 and np.isfinite(scores[order[1]]) else math.nan
    best_score = float(scores[best])
    pixel = (float(pos[best, 0]), float(pos[best, 1]))
    if not np.isfinite(best_score):
        return MarkerResult.not_found(f"none of the {n} candidate positions has enough unwrapped pixels around it "
                                      "to test", n)
    margin_ok = not np.isfinite(runner) or best_score - runner >= search.min_margin
    gamma_note = (f"projector gamma {g:g}" if search.projector_gamma is not None
                  else f"projector gamma unknown, best fit {g:g}")
    if best_score < search.min_score or not margin_ok:
        why = (f"best candidate at ({pixel[0]:.1f}, {pixel[1]:.1f}) has score {best_score:.2f} "
               f"(ratio {ratios[best]:.2f}, expected {expected[best]:.2f} with the {gamma_note})")
        if not margin_ok:
            why += f", not clear of the runner-up ({runner:.2f})"
        else:
            why += f", below the minimum {search.min_score:.2f}"
        return MarkerResult(False, (math.nan, math.nan), best_score, float(ratios[best]), 0, 0, n, runner,
                            f"marker not found: {why}", float(expected[best]), float(g))
    return MarkerResult(True, pixel, best_score, float(ratios[best]), int(ks[best]), int(comps[best]), n, runner, "",
                        float(expected[best]), float(g))

class ComponentMarkers(NamedTuple):
    """Further crosses found on single components (:func:`find_component_markers`).

    Attributes
    ----------
    components : (M,) int64, the components a cross anchors (each once)
    offsets : (M,) int64, ``k`` of each: absolute phase = its relative phase + 2 pi k
    results : tuple of M MarkerResult, the cross that anchors each (the best-scored one where
        several agree)
    n_searched : int, (component, cross) pairs searched
    n_conflicting : int, components on which two crosses were found with different offsets (left out)
    """

    components: np.ndarray
    offsets: np.ndarray
    results: tuple
    n_searched: int
    n_conflicting: int

def find_component_markers(search: MarkerSearch, phase_to_depth: PhaseToDepth, phi_pad: np.ndarray,
                           mod_pad: np.ndarray, avg_pad: np.ndarray, lab_pad: np.ndarray, ord_pad: np.ndarray,
                           comp_of: np.ndarray, total_off: np.ndarray, valid_pad: np.ndarray | None,
                           components, gamma: float) -> ComponentMarkers:
    """Search each further cross (``search.extra``) on each of ``components`` alone.

    Each search is :func:`find_marker`'s (candidates along the cross's own epipolar curve, the
    footprint shape test, ``min_score`` and ``min_margin``) with the candidates restricted to the
    component (its pixels on the curve, and the usable pixels off the components whose nearest
    component pixel along the fringes is one of its), so each component that holds a cross finds
    its own fringe order.
    ``gamma`` is the projector gamma the main cross was found with (``MarkerResult.gamma``): one
    projector, one response. A component on which two crosses give different offsets is left out
    (and counted).

    Parameters
    ----------
    search : MarkerSearch
    phase_to_depth : PhaseToDepth
    phi_pad, mod_pad, avg_pad : (H+2, W+2) float32, padded wrapped phase (rad), ``B`` and ``A`` (DN)
    lab_pad, ord_pad : (H+2, W+2) int32, region label and fringe order of each padded pixel
    comp_of, total_off : (L + 1,) int32, component and order offset of each label
    valid_pad : (H+2, W+2) uint8 or None, usable pixels
    components : sequence of int, the components to search
    gamma : float > 0

    Returns
    -------
    ComponentMarkers
    """
    if not (isinstance(gamma, (int, float)) and math.isfinite(gamma) and gamma > 0):
        raise DecodeError(f"gamma: expected the positive projector gamma the main cross was found with, got {gamma!r}")
    if valid_pad is None:
        valid_pad = np.zeros(lab_pad.shape, np.uint8)
    found: dict[int, list[MarkerResult]] = {}
    n_searched = 0
    for c in components:
        c = int(c)
        for cross in search.extra:
            n_searched += 1
            r = _find_cross(search, cross, phase_to_depth, phi_pad, mod_pad, avg_pad, lab_pad, ord_pad, comp_of,
                            total_off, valid_pad, (float(gamma),), c)
            if r.found:
                found.setdefault(c, []).append(r)
    comps, offsets, results = [], [], []
    n_conflicting = 0
    for c, rs in found.items():
        if len({r.fringe_offset for r in rs}) > 1:
            n_conflicting += 1
            continue
        comps.append(c)
        offsets.append(rs[0].fringe_offset)
        results.append(max(rs, key=lambda r: r.score))
    return ComponentMarkers(np.asarray(comps, np.int64), np.asarray(offsets, np.int64), tuple(results), n_searched,
                            n_conflicting)

def find_further_marker(search: MarkerSearch, phase_to_depth: PhaseToDepth, phi_pad: np.ndarray,
                        mod_pad: np.ndarray, avg_pad: np.ndarray, valid_pad: np.ndarray, comp_pad: np.ndarray,
                        ord_pad: np.ndarray, n_components: int, sizes: np.ndarray) -> MarkerResult:
    """The absolute phase from a further cross when the main one is not seen whole.

    At some distances the main cross falls on a silhouette (the projector axis sweeps across the
    face with depth) and one of its arms off the surface, so :func:`find_marker` can't find it.
    Every component of at least ``search.min_component`` pixels that a further cross's curve
    crosses is searched for each further cross (:func:`find_marker`'s candidates, shape test,
    ``min_score`` and ``min_margin``, restricted to the component; the search's projector gamma,
    or the best of :data:`GAMMA_RANGE` when it has none). A component on which two crosses give
    different offsets is left out; of the others, the largest is the target: the result is its
    best-scored cross, with its offset and the gamma it was found with (the other components'
    crosses are then checked against the links by :func:`anchor_with_crosses`).

    Parameters
    ----------
    search, phase_to_depth : the decoder's
    phi_pad, mod_pad, avg_pad : (H+2, W+2) float32, padded wrapped phase (rad), ``B``, ``A`` (DN)
    valid_pad : (H+2, W+2) uint8, usable pixels
    comp_pad, ord_pad : (H+2, W+2) int32, component (1 .. n_components, 0: none) and fringe order
        of each pixel in its component's frame (not modified)
    n_components : int
    sizes : (n_components + 1,) int64, pixels of each component

    Returns
    -------
    MarkerResult of the target component (``found`` False, with the reason, when no further cross
    is found whole on any component)
    """
    n = int(n_components)
    sizes = np.asarray(sizes)
    if sizes.shape != (n + 1,):
        raise DecodeError(f"sizes: expected ({n + 1},) component sizes, got shape {sizes.shape}")

    if not search.extra or n < 1:
        return MarkerResult.not_found("the pattern has no further crosses" if not search.extra
                                      else "nothing could be unwrapped")
    touched = _on_further_curves(search, comp_pad, valid_pad, n)
    touched[0] = False
    wanted = np.flatnonzero(touched & (sizes >= search.min_component))
    if wanted.size == 0:
        return MarkerResult.not_found(f"no component of at least {search.min_component} px lies on a further "
                                      "cross's curve")
    identity = np.arange(n + 1, dtype=np.int32)
    no_offset = np.zeros(n + 1, np.int32)
    found: dict[int, list[MarkerResult]] = {}
    for c in wanted.tolist():
        for cross in search.extra:
            r = _find_cross(search, cross, phase_to_depth, phi_pad, mod_pad, avg_pad, comp_pad, ord_pad, identity,
                            no_offset, valid_pad, None, int(c))
            if r.found:
                found.setdefault(int(c), []).append(r)
    agreed = {c: rs for c, rs in found.items() if len({r.fringe_offset for r in rs}) == 1}
    if not agreed:
        why = ("further crosses give different fringe orders on one component" if found
               else f"no further cross found on the {wanted.size} components on their curves")
        return MarkerResult.not_found(why)
    target = max(agreed, key=lambda c: int(sizes[c]))
    return max(agreed[target], key=lambda r: r.score)
