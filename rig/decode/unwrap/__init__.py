"""Spatial phase unwrapping that refuses doubtful pixels rather than guessing.

The wrapped phase ``phi`` is unwrapped into ``phi + 2 pi n`` with an integer
fringe order ``n`` per pixel, in three stages of one or two passes each:

1. **Reliability and edges.** Each usable pixel gets a reliability measure
   from the wrapped second differences along the row, the column and both
   diagonals (Herráez et al. 2002, see References),
   ``D = sqrt(H^2 + V^2 + D1^2 + D2^2)`` with
   ``H = wrap(phi[i, j+1] - phi[i, j]) - wrap(phi[i, j] - phi[i, j-1])``: it
   grows with noise (low modulation) and with phase curvature (discontinuities,
   the steep sides of the nose, aliased fringes). Pixels with
   ``D > max_curvature`` are not unwrapped. The edge between two 4-neighbours
   is *reliable* when

   * its wrapped step is at most ``max_jump``: a step near pi is as likely
     ``d`` as ``d -+ 2 pi``;
   * (``ordering``) along image rows it does not step against the order of
     the projector coordinate: on any surface that both devices see, the
     projector coordinate is monotonic along the epipolar lines (the rows, for a
     horizontal baseline), so a step the wrong way is a mixed pixel or an
     occlusion, where the true jump is unknown;
   * (``average`` given) the average intensity changes by less than
     ``texture_step`` (and ``texture_min_dn``): a depth discontinuity whose
     phase jump happens to be a whole number of fringes is invisible in the
     phase, but the two surfaces are shaded differently (the jaw line over the
     neck, a bust's silhouette against the wall). This test also cuts at albedo
     edges and folds (irises, nostrils, the mouth), which costs coverage there.
     (``texture_valleys``) A pixel darker than both its neighbours above and
     below by together more than the texture step cuts its vertical edges: a
     slanted jaw line can show as a one-pixel dark line (grazing, mixed
     pixels) whose two steps each pass the step test.

   The two pixels of an unreliable edge are *cut* pixels: phase cuts (jump,
   ordering) sit on a discontinuity, texture cuts on a shading step.
2. **Core regions.** Usable pixels farther than ``cut_margin`` (Manhattan
   distance) from every cut pixel are joined, in one raster pass, into
   regions by a union-find that carries the fringe-order offsets between
   provisional labels. A pixel whose upper and left neighbours imply
   different orders (a residue of the phase field) is rejected. The margin
   closes short gaps in the cut lines along a discontinuity, so that a few
   reliable-looking edges across a silhouette don't bridge two surfaces.
3. **Growth.** The pixels left out (near cuts, rejected) are added in order
   of reliability (a bucket queue), at most ``max_growth`` steps from a core
   region, each accepted only when all its unwrapped neighbours across
   reliable edges agree on its region and order. Regions are never merged:
   two regions that touch after the growth meet across a discontinuity or
   through a gap in one, and the relation of their orders would be a guess.
   Where they touch, the contact pixels and the grown pixels within
   ``cut_margin + 1`` of the contact are dropped; so are the pixels within
   ``cut_drop_radius`` of a phase cut (at a real silhouette they see both
   surfaces). Regions smaller than ``min_component`` are dropped.

Every reliable edge inside a component is consistent by construction. The
fringe orders of a component are relative to an arbitrary start: each
component is anchored separately (by the marker). What this cannot see: a
discontinuity whose jump is a whole number of fringes, with the same shading
on both sides, along a line without any other cut (the unwrapping then joins
the two surfaces with a wrong relative order): the texture cuts, the
valleys and the cut margin are there to close that gap at silhouettes.

The modules hold one step each: :mod:`~rig.decode.unwrap._edges` (stage 1),
:mod:`~rig.decode.unwrap._core` (stage 2), :mod:`~rig.decode.unwrap._grow`
(stage 3), :mod:`~rig.decode.unwrap._dilate` and
:mod:`~rig.decode.unwrap._finish` (the cut dilations and the final
components), and :mod:`~rig.decode.unwrap._api` the settings, the result and
:func:`unwrap_phase` over them.

References
----------
M. A. Herráez, D. R. Burton, M. J. Lalor and M. A. Gdeisat, "Fast
two-dimensional phase-unwrapping algorithm based on sorting by reliability
following a noncontinuous path", Applied Optics 41(35), 7437-7444 (2002): the
reliability measure of stage 1 (the unwrapping order here is a region growth,
not the paper's sorted edges).
"""

from rig.decode.unwrap._api import (UnwrapResult, UnwrapSettings, _check_settings, _unwrap_regions, infer_ordering,
                                    unwrap_phase)
from rig.decode.unwrap._codes import _UNREL, N_BINS

__all__ = ["UnwrapResult", "UnwrapSettings", "unwrap_phase", "infer_ordering", "N_BINS"]
