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

One step per module: ``_sweep`` (the evidence sweep along rows and columns),
``links`` (the votes per pair of components, and which encloses which),
``anchoring`` (the offsets, their propagation from the anchored component, the
folding of anchored components into one), ``holes`` (the hole filling, over
its kernels in ``_holes``) and ``settings`` (the thresholds of the anchoring).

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
  does (the jaw line over the neck does, with many unanimous wrong votes), so
  surface gaps count only between a component and one that encloses it: at
  least ``min_enclosure`` of its *exits* (the ends of its runs along rows and
  columns, and what lies within ``max_gap`` beyond) meet the other component.
  Islands inside the face (lips, nostrils) are enclosed; the neck, which
  reaches the image border, is not.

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

from rig.decode.components.anchoring import ComponentAnchors, anchor_components, merge_anchored
from rig.decode.components.holes import fill_holes
from rig.decode.components.links import pair_links
from rig.decode.components.settings import AnchorSettings

__all__ = ["AnchorSettings", "ComponentAnchors", "anchor_components", "fill_holes", "merge_anchored", "pair_links"]
