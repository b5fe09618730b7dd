"""Finding the absolute-phase marker in the camera image.

The marker (see :mod:`rig.patterns`) is a cross centred on the projector pixel
``(u_m, v_m)`` inside which the fringe modulation is ``contrast`` times lower,
at the same average intensity: the data modulation ``B / A`` drops there by
exactly ``contrast``, whatever the albedo. Its centre lies on the projector
ray through ``(u_m, v_m)``, whose image in the camera is the *epipolar curve*
of the marker (a curve: the camera lens distorts it). The search:

1. **Candidates.** Along the epipolar curve (sampled every half pixel over
   the decoder's depth range), each unwrapped pixel proposes the fringe-order
   offset ``k`` that brings its absolute phase ``unwrapped + 2 pi k`` nearest
   to the marker's ``phi_m``: one hypothesis per fringe period along the curve,
   each placed where its absolute phase is nearest to ``phi_m`` (so the
   wrapped phase there agrees with the marker's known phase; when the cross's
   centre is in a shadow, at the nearest visible part of its arm).
2. **Shape test.** For each hypothesis, every pixel of the component in a
   window around the crossing is triangulated with it and projected into the
   projector (with its distortion), which gives the projector pixel it sees:
   so the expected footprint of the cross is known exactly, on any surface
   shape or tilt. The score compares ``B / A`` inside the footprint (away from
   its edges) with ``B / A`` around it: ``ratio = mean_in / mean_out`` is
   ``contrast`` for the right hypothesis and about 1 for the others (whose
   footprint is a fringe period away). ``score = (r0 - ratio) / (r0 - rm)``
   with ``rm`` and ``r0`` the ratios expected with and without the marker.
   With a linear projector they are ``contrast`` and 1. A projector gamma
   (``E = p ** gamma``, the calibration's ``projector_gamma``) darkens the
   cross's average too and makes ``B/A`` depend on the phase, so ``rm`` and
   ``r0`` come from the pattern levels (offset, modulation, contrast) through
   that response, weighted by where the footprint samples the phase, with the
   room light fitted to ``B/A`` around the footprint
   (:func:`expected_marker_ratios`). The unwrapper may cut such a darkened
   cross off its surface: usable pixels off the component take their phase
   from the nearest component pixel along the fringes.
   A hypothesis is tested only when both arms of the cross are seen in its
   footprint (at least ``_MIN_ARM_PIXELS`` each) and its inside holds at
   least a quarter of the pixels the best-seen hypothesis has; its score is
   the lowest of the whole cross's and each arm's (a cross darkens both arms;
   a dark streak on a face darkens one).
3. **Decision.** The marker is found when the best score is at least
   ``min_score`` and beats the runner-up by ``min_margin``; otherwise the
   result says why it was not. Without a calibrated gamma every gamma of
   :data:`GAMMA_RANGE` is tried and the one that brings the best score
   nearest 1 is kept for the decision.
4. **Further crosses.** The pattern's further crosses (``spec.marker.extra_centers``:
   by default a lattice over the whole projector frame) each have their own epipolar curve
   (:class:`CrossCurve`, precomputed by :func:`marker_search`). After the links
   between components (:func:`rig.decode.components.anchor_components`), each
   unanchored component of at least ``min_component`` pixels that a further
   cross's curve crosses is searched for the crosses with the same candidates,
   shape test, scores and margins, restricted to that component, at the gamma
   the main cross was found with (:func:`find_component_markers`); a cross found
   there gives the component its own fringe order, and the components linked to
   it theirs (:func:`anchor_with_crosses`). Two crosses, or a cross and the
   links, that give one component different orders leave it out. When the main
   cross itself is not seen whole (the projector's axis sweeps across the face
   with depth, and at some distances the cross lands on a silhouette, where one
   of its arms has no usable fringes), every component on a further cross's
   curve is searched the same way, with the gamma unknown as for the main cross,
   and the largest one a cross anchors takes the main cross's place
   (:func:`find_further_marker`).

The modules hold one step each: :mod:`~rig.decode.marker._search` (the set-up
and the crosses' curves), :mod:`~rig.decode.marker._candidates` (step 1),
:mod:`~rig.decode.marker._footprint` (the footprint test of step 2),
:mod:`~rig.decode.marker._response` (the ratios expected under a gamma),
:mod:`~rig.decode.marker._find` (steps 2 and 3 for one cross, and the further
crosses' searches) and :mod:`~rig.decode.marker._anchor` (step 4's anchoring).

References
----------
S. Zhang and P. S. Huang, "High-resolution, real-time three-dimensional shape
measurement", Optical Engineering 45(12), 123601 (2006): a small cross
projected with the fringes, found in the data-modulation image, gives the
absolute phase (here the cross lowers the modulation; the search along the
epipolar curves and the footprint test are additions).
"""

from rig.decode.marker._anchor import VIA_CROSS, CrossAnchoring, anchor_with_crosses
from rig.decode.marker._find import (ComponentMarkers, MarkerResult, find_component_markers, find_further_marker,
                                     find_marker)
from rig.decode.marker._response import (GAMMA_RANGE, expected_cross_ratios, expected_marker_ratios,
                                        modulation_ratio_model)
from rig.decode.marker._search import CrossCurve, MarkerSearch, marker_search

__all__ = ["MarkerResult", "MarkerSearch", "CrossCurve", "marker_search", "find_marker", "modulation_ratio_model",
           "expected_marker_ratios", "expected_cross_ratios", "GAMMA_RANGE", "ComponentMarkers",
           "find_component_markers", "CrossAnchoring",
           "anchor_with_crosses", "find_further_marker", "VIA_CROSS"]
