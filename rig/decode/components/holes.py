"""The fringe orders of the usable pixels that the unwrapping left out inside an anchored component.

A *hole* is a 4-connected set of reliable pixels (usable and with a small phase curvature: the
unwrapping's reliability buckets), away from the phase cuts (near them a pixel may see two surfaces),
outside every component or in an *open* one: a component without fringe order of at most
``max_open`` pixels (the core regions that the shading edges of the lips leave). Only a hole that
touches exactly one other component, an anchored one (or, given the anchored components' offsets,
only anchored ones), and has at most ``max_hole`` pixels is filled: a hole that also touches a large
component without order (the neck, where one side's order would be carried onto the other surface)
is left alone.

The hole is filled piece by piece, so that one doubtful edge does not cost all of it. Its *pieces*
are its pixels joined by the unwrapping's reliable edges (no jump, ordering or shading step), each
ordered in its own frame. A *link* is an edge from a piece to the component or to another piece whose
wrapped step is at most ``max_jump`` (along rows not against the rig's ordering); it gives the
piece's order offset.

* Refused outright: a piece with a residue, or with a small-step edge inside it that disagrees with
  its orders; a piece beside a *way out* that its reliable links don't outweigh. A way out is an edge
  to a pixel darker than ``min_dn`` (nothing there: a silhouette) or to a usable but unreliable pixel
  (a steep or broken phase): there the piece may reach another surface (the neck behind the jaw line,
  one fringe off and invisible in the phase), and its links may agree on the wrong order. A *reliable
  link* is one to the anchored component(s) across an edge the unwrapping trusts (no shading step
  either, which is what separates the neck from the jaw). Such a piece is refused unless it has at
  least as many reliable links as edges to ways out, and at least ``dark_links`` (beside darkness) or
  ``edge_links`` (beside unreliable pixels); in a hole that touches anchored components of two
  surfaces (the face and a neck behind the chin's shadow), where a piece may span both through the dim
  crease under the jaw, at least ``between_links``. A mixed pixel or a thin strip along the silhouette
  has few reliable links, a piece of the surface is joined to the component along more of its border
  than it meets the way out. Unreliable pixels of an *island* are no way out: a 4-connected blob of at
  most 400 usable, unreliable pixels outside every component whose every neighbour is a pixel of the
  hole or of the anchored component (a crease, the line of the lips: no way to another surface through
  it).
* Kept: a piece whose links to the component and to kept pieces, at least ``min_links`` of them, all
  give one offset; refused when they give two.
* Checked: every link between kept pieces and the component must agree; the kept pieces around a
  refused piece without residue must imply one offset for it; a kept piece linked to a refused one (a
  doubtful place) must have had its offset from two sources (the component, kept pieces), or from at
  least ``strong_links`` links to the component, not from one neighbour alone. Where not, the kept
  pieces involved are refused and the rest is decided again.

So the filled pixels agree with every small-step edge among them and to the component. What this
cannot see: a piece on another surface whose every link to the component and to its kept neighbours
crosses a jump of a whole fringe (its links then agree on the wrong order), across edges that the
unwrapping trusts, more of them than it has edges to ways out.
"""

from __future__ import annotations

import numpy as np

from rig.decode.components._holes import _Components, _fill_holes, _kinds, _Pixels, _Rules
from rig.decode.errors import DecodeError

__all__ = ["fill_holes"]


def fill_holes(phi_pad: np.ndarray, avg_pad: np.ndarray, qbin_pad: np.ndarray, valid_pad: np.ndarray,
               kr_pad: np.ndarray, kd_pad: np.ndarray, near_pad: np.ndarray, comp_pad: np.ndarray, ord_pad: np.ndarray,
               anchored: np.ndarray, ordering: int, max_jump: float = 2.0, max_hole: int = 16000, max_open: int = 2000,
               min_links: int = 2, min_dn: float = 3.0, component_sizes: np.ndarray | None = None, scratch=None,
               row_lo: np.ndarray | None = None, row_hi: np.ndarray | None = None,
               offsets: np.ndarray | None = None, edge_links: int = 4, dark_links: int = 16,
               between_links: int = 32, strong_links: int = 16, refused: np.ndarray | None = None) -> int:
    """Give fringe orders to the usable pixels that the unwrapping left out inside an anchored component,
    hole by hole and piece by piece (see :mod:`rig.decode.components.holes`).

    Works in place on the decoder's padded scratch arrays: kept pixels get the component's label in
    ``comp_pad`` and their order in its frame in ``ord_pad``; nothing else changes.

    Parameters
    ----------
    phi_pad, avg_pad : (H+2, W+2) float32, wrapped phase (rad) and ``A`` (DN), padded
    qbin_pad : (H+2, W+2) uint8, the unwrapping's reliability buckets (255: not reliable)
    valid_pad : (H+2, W+2) uint8, usable pixels
    kr_pad, kd_pad : (H+2, W+2) int8, the unwrapping's order steps to the right and down (100: an edge
        it does not trust: a jump, ordering or shading step)
    near_pad : (H+2, W+2) uint8, pixels near a phase cut
    comp_pad, ord_pad : (H+2, W+2) int32, component (0: none) and fringe order of each pixel; written
    anchored : (n_components + 1,) bool, components with a fringe order
    ordering : +1, -1 or 0, the rig's ordering sign along rows
    max_jump : float, rad; the largest wrapped step of a link
    max_hole, max_open : int, pixels; the largest hole, and the largest open component
    min_dn : float, DN; darker pixels see nothing
    min_links, edge_links, dark_links, between_links, strong_links : int, links; see
        :mod:`rig.decode.components.holes`
    component_sizes : (n_components + 1,) pixels per component (default: counted in ``comp_pad``; the
        decoder passes the unwrapping's)
    scratch : None, or (hole (N,) int32, stack (N,) int32, members (>= max_hole + 1,) int32) work
        arrays with N the padded pixel count (the decoder passes its own)
    row_lo, row_hi : (H+2,) int64 or None, first and last usable column of each padded row (default: all)
    refused : None, or (n_components + 1,) bool, components whose fringe order was refused (a cross
        contradicts it): never filled, whatever their size; they block a hole as a large component does
    offsets : None, or (n_components + 1,) int fringe-order offsets of the anchored components
        (absolute order = order + offsets[c]): then a hole may touch several anchored components, its
        links to each count in one frame, and it is filled in the frame of the first it meets (the
        decoder passes the link anchoring's, so that a hole between the face and a cheek anchored
        behind the nose's shadow is filled; the pieces linked to both sides must agree with both)

    Returns
    -------
    int, the pixels filled
    """
    _check_thresholds(max_hole, max_open, min_links, edge_links, dark_links, between_links, strong_links)
    anchored, sizes, frame = _checked_arrays(phi_pad, avg_pad, qbin_pad, valid_pad, kr_pad, kd_pad, near_pad, comp_pad,
                                             ord_pad, anchored, component_sizes, offsets)
    hp, wp = np.shape(phi_pad)
    if scratch is None:
        scratch = (np.empty(hp * wp, np.int32), np.empty(hp * wp, np.int32), np.empty(max_hole + 1, np.int32))
    if row_lo is None or row_hi is None:
        row_lo = np.zeros(hp, np.int64)
        row_hi = np.full(hp, wp - 1, np.int64)
    pixels = _Pixels(phi_pad.ravel(), avg_pad.ravel(), qbin_pad.ravel(), valid_pad.ravel(), kr_pad.ravel(),
                     kd_pad.ravel(), near_pad.ravel(), hp, wp)
    if refused is not None:
        sizes = np.where(np.asarray(refused, bool), max(int(max_open), 0) + 1, sizes)
    components = _Components(comp_pad.ravel(), ord_pad.ravel(), _kinds(anchored, sizes, int(max_open)), frame)
    rules = _Rules(float(min_dn), float(max_jump), int(ordering), int(max_hole), int(min_links), 400,
                   offsets is not None, int(edge_links), int(dark_links), int(between_links), int(strong_links))
    return int(_fill_holes(pixels, components, row_lo, row_hi, tuple(scratch), rules))


def _check_thresholds(max_hole, max_open, min_links, edge_links, dark_links, between_links, strong_links):
    if max_hole < 1 or max_open < 0 or min_links < 1:
        raise DecodeError(f"max_hole, max_open, min_links: expected >= 1, >= 0, >= 1, got {max_hole}, {max_open}, "
                          f"{min_links}")
    if min(edge_links, dark_links, between_links, strong_links) < 1:
        raise DecodeError(f"edge_links, dark_links, between_links, strong_links: expected >= 1 each, got {edge_links}, "
                          f"{dark_links}, {between_links}, {strong_links}")


def _checked_arrays(phi_pad, avg_pad, qbin_pad, valid_pad, kr_pad, kd_pad, near_pad, comp_pad, ord_pad, anchored,
                    component_sizes, offsets):
    """:func:`fill_holes`' arrays checked: (anchored (n_components + 1,) bool, component sizes, frame
    (n_components + 1,) int64 offsets, 0 without ``offsets``)."""
    shape = np.shape(phi_pad)
    for name, arr in (("avg_pad", avg_pad), ("qbin_pad", qbin_pad), ("valid_pad", valid_pad), ("kr_pad", kr_pad),
                      ("kd_pad", kd_pad), ("near_pad", near_pad), ("comp_pad", comp_pad), ("ord_pad", ord_pad)):
        if np.shape(arr) != shape or len(shape) != 2:
            raise DecodeError(f"{name}: expected a 2-D array of the shape of phi_pad {shape}, got {np.shape(arr)}")
    anchored = np.asarray(anchored, bool)
    if component_sizes is None:
        component_sizes = np.bincount(np.asarray(comp_pad).ravel().clip(0), minlength=anchored.size)
    sizes = np.asarray(component_sizes)
    if anchored.ndim != 1 or anchored.size == 0 or sizes.shape != anchored.shape:
        raise DecodeError(f"anchored, component_sizes: expected two (n_components + 1,) arrays, got shapes "
                          f"{anchored.shape} and {sizes.shape}")
    if offsets is None:
        return anchored, sizes, np.zeros(anchored.size, np.int64)
    frame = np.asarray(offsets, np.int64)
    if frame.shape != anchored.shape:
        raise DecodeError(f"offsets: expected an (n_components + 1,) = {anchored.shape} array, got shape "
                          f"{frame.shape}")
    return anchored, sizes, frame
