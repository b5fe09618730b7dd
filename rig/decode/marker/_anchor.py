"""The further crosses anchoring the components that the main cross and the links miss."""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from rig.decode.components import AnchorSettings, ComponentAnchors, anchor_components
from rig.decode.marker._candidates import _on_further_curves
from rig.decode.marker._find import ComponentMarkers, find_component_markers
from rig.decode.marker._search import MarkerSearch
from rig.decode.triangulate import PhaseToDepth


class CrossAnchoring(NamedTuple):
    """The component anchoring after the further crosses (:func:`anchor_with_crosses`).

    Attributes
    ----------
    anchors : ComponentAnchors, the link anchoring with the crosses' components added (``via``
        :data:`VIA_CROSS` for a component a cross anchors, 1 for one linked to it: both stay apart
        from the main component until the decoder has filled the holes)
    markers : ComponentMarkers, what the search found
    n_marker_anchored : int, components anchored through a further cross (its own and those linked to it)
    n_confirmed : int, components that the links had anchored already, at the offset the cross gives
    n_conflicts : int, crosses whose offset the links (or another cross) contradict: neither is
        trusted, the component is left out
    """

    anchors: ComponentAnchors
    markers: ComponentMarkers
    n_marker_anchored: int
    n_confirmed: int
    n_conflicts: int

#: ``ComponentAnchors.via`` of a component anchored by a further cross of the marker
VIA_CROSS = 2

@numba.njit(cache=True, nogil=True)
def _component_sizes(comp_pad, n, wanted):
    """(n + 1,) int64: pixels of each component with ``wanted[c]`` (0 for the others)."""
    sizes = np.zeros(n + 1, np.int64)
    flat = comp_pad.ravel()
    for x in range(flat.size):
        c = flat[x]
        if 0 < c <= n and wanted[c]:
            sizes[c] += 1
    return sizes

def _single_anchor(n: int, c: int, k: int) -> ComponentAnchors:
    """ComponentAnchors of component ``c`` alone at offset ``k``."""
    offsets = np.zeros(n + 1, np.int32)
    offsets[c] = k
    anchored = np.zeros(n + 1, bool)
    anchored[c] = True
    return ComponentAnchors(offsets=offsets, anchored=anchored, n_anchored=1, votes=np.zeros(n + 1, np.int64),
                            dissent=np.zeros(n + 1), residual=np.zeros(n + 1), via=np.full(n + 1, -1, np.int8))

def anchor_with_crosses(search: MarkerSearch, phase_to_depth: PhaseToDepth, phi_pad: np.ndarray,
                        mod_pad: np.ndarray, avg_pad: np.ndarray, valid_pad: np.ndarray, comp_pad: np.ndarray,
                        ord_pad: np.ndarray, n_components: int, anchors: ComponentAnchors, main_component: int,
                        gamma: float, ordering: int, shadow_side: int, settings: AnchorSettings, *,
                        row_lo: np.ndarray, row_hi: np.ndarray) -> CrossAnchoring:
    """Anchor the components the main cross and the links miss with the further crosses.

    Every component that the links (``anchors``, from
    :func:`rig.decode.components.anchor_components`) did not anchor, that a further cross's
    epipolar curve crosses and that has at least ``search.min_component`` pixels is searched for a
    further cross (:func:`find_component_markers`). It takes the cross's offset, and the
    components linked to it (``anchor_components`` from it: its islands, the surfaces behind its
    shadows) theirs; a group that contradicts an anchored component or another cross is left out.
    With ``search.check_anchored`` the components the links anchored are searched as well: a cross
    must give the links' offset there, else neither is trusted and the component is left out.

    Parameters
    ----------
    search, phase_to_depth, phi_pad, mod_pad, avg_pad, valid_pad, comp_pad, ord_pad, n_components :
        as for :func:`find_further_marker`
    anchors : ComponentAnchors from the main cross's component
    main_component : int, the main cross's component
    gamma : float, the projector gamma the main cross was found with
    ordering, shadow_side, settings : as for ``anchor_components``
    row_lo, row_hi : (H+2,) int64, first and last usable column of each padded row

    Returns
    -------
    CrossAnchoring
    """
    n = int(n_components)
    none = ComponentMarkers(np.zeros(0, np.int64), np.zeros(0, np.int64), (), 0, 0)
    if not search.extra or n < 2:
        return CrossAnchoring(anchors, none, 0, 0, 0)
    touched = _on_further_curves(search, comp_pad, valid_pad, n)
    touched[main_component] = False
    if not search.check_anchored:
        touched &= ~anchors.anchored
    if not touched.any():
        return CrossAnchoring(anchors, none, 0, 0, 0)
    wanted = np.flatnonzero(_component_sizes(comp_pad, n, touched) >= search.min_component)
    if wanted.size == 0:
        return CrossAnchoring(anchors, none, 0, 0, 0)
    identity = np.arange(n + 1, dtype=np.int32)
    markers = find_component_markers(search, phase_to_depth, phi_pad, mod_pad, avg_pad, comp_pad, ord_pad, identity,
                                     np.zeros(n + 1, np.int32), valid_pad, wanted, gamma)
    n_conflicts = markers.n_conflicting
    if markers.components.size == 0:
        return CrossAnchoring(anchors, markers, 0, 0, n_conflicts)
    offsets = anchors.offsets.copy()
    anchored = anchors.anchored.copy()
    votes, dissent, residual, via = (anchors.votes.copy(), anchors.dissent.copy(), anchors.residual.copy(),
                                     anchors.via.copy())
    n_confirmed = 0
    distrusted = np.zeros(n + 1, bool)
    groups = []  # (cross component, its group's ComponentAnchors)
    for c, k in zip(markers.components.tolist(), markers.offsets.tolist()):
        if anchors.anchored[c]:
            if int(anchors.offsets[c]) == k:
                n_confirmed += 1
            else:  # the links and the cross disagree: trust neither
                n_conflicts += 1
                anchored[c] = False
                distrusted[c] = True
            continue
        groups.append((c, k))
    # the links from a cross's component: needed only where components are left that neither the
    # links from the main cross nor a cross anchor (the links are symmetric, so a component linked to
    # an anchored one is anchored already)
    lone = ~anchors.anchored
    lone[0] = False
    lone[[c for c, _ in groups]] = False
    for a, (c, k) in enumerate(groups):
        if lone.any():
            group = anchor_components(phi_pad, mod_pad, avg_pad, valid_pad, comp_pad, ord_pad, n, c, k, ordering,
                                      shadow_side, settings, row_lo=row_lo, row_hi=row_hi)
        else:
            group = _single_anchor(n, c, k)
        groups[a] = (c, group)
    # a group must agree with the link anchoring and with every other group wherever they meet
    bad = set()
    for a, (c, g) in enumerate(groups):
        if (g.anchored & anchors.anchored & (g.offsets != anchors.offsets)).any():
            bad.add(a)
        for b in range(a + 1, len(groups)):
            h = groups[b][1]
            if (g.anchored & h.anchored & (g.offsets != h.offsets)).any():
                bad.update((a, b))
    n_conflicts += len(bad)
    n_marker = 0
    for a, (c, g) in enumerate(groups):
        if a in bad:
            continue
        new = g.anchored & ~anchored & ~distrusted
        offsets[new] = g.offsets[new]
        votes[new], dissent[new], residual[new] = g.votes[new], g.dissent[new], g.residual[new]
        via[new] = 1
        via[c] = VIA_CROSS
        anchored[new] = True
        n_marker += int(new.sum())
    via[~anchored] = -1
    offsets[~anchored] = 0
    votes[~anchored] = 0
    out = ComponentAnchors(offsets=offsets, anchored=anchored, n_anchored=int(anchored.sum()), votes=votes,
                           dissent=dissent, residual=residual, via=via)
    return CrossAnchoring(out, markers, n_marker, n_confirmed, n_conflicts)
