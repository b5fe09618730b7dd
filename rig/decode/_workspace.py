"""Work buffers of the decoder, allocated once per image size and reused from set to set.

Fresh multi-megabyte arrays cost page faults on every set (about as much as a
kernel pass); the decoder's outputs are allocated per set, its scratch arrays
live here. A workspace serves one decode at a time.
"""

from __future__ import annotations

import numpy as np

__all__ = ["Workspace"]


class Workspace:
    """Padded (H+2, W+2) scratch arrays for an (H, W) image; the 1-pixel borders stay zero."""

    def __init__(self, h: int, w: int):
        hp, wp = h + 2, w + 2
        n = hp * wp
        self.shape = (h, w)
        # fringe kernel outputs (interior overwritten on every set; borders never written)
        self.phi_pad = np.zeros((hp, wp), np.float32)
        self.mod_pad = np.zeros((hp, wp), np.float32)
        self.avg_pad = np.zeros((hp, wp), np.float32)
        self.valid_pad = np.zeros((hp, wp), np.uint8)
        # unwrapping
        self.qbin_pad = np.empty((hp, wp), np.uint8)
        self.kr_pad = np.empty((hp, wp), np.int8)
        self.kd_pad = np.empty((hp, wp), np.int8)
        self.cut_pad = np.empty((hp, wp), np.uint8)
        self.row_cut = np.empty(hp, np.uint8)
        # after the unwrapping: the phase cuts dilated by cut_drop_radius in near_pad when that is > 0
        # (drop_pad is not written then), else in drop_pad
        self.near_pad = np.empty((hp, wp), np.uint8)
        self.drop_pad = np.empty((hp, wp), np.uint8)
        self.lab_pad = np.empty((hp, wp), np.int32)  # provisional labels (written around the row spans only)
        self.comp_pad = np.zeros((hp, wp), np.int32)
        self.ord_pad = np.empty((hp, wp), np.int32)
        self.grown_pad = np.empty((hp, wp), np.uint8)  # scratch flags (the open-border marks)
        # the growth's per-pixel state: never cleared (read only where written)
        self.depth = np.empty(n, np.uint8)
        self.queued = np.empty(n, np.uint8)
        self.nxt = np.empty(n, np.int32)
        self.rest = np.empty(n, np.int32)
        cap = n // 2 + 2
        self.parent = np.empty(cap, np.int32)
        self.offs = np.empty(cap, np.int32)
        self.label_size = np.empty(cap, np.int64)
        # per provisional label (rig.decode.unwrap._core's _flatten and _rank_components; 2 cap for the
        # grown pixels' labels)
        self.root_of = np.empty(2 * cap, np.int32)
        self.off_of = np.empty(2 * cap, np.int32)
        self.comp_of = np.empty(2 * cap, np.int32)
        self.root_size = np.empty(cap, np.int64)
        self.sizes = np.empty(cap, np.int64)
        cap_c = max(4096, n // 16)
        self.c_p = np.empty(cap_c, np.int32)
        self.c_q = np.empty(cap_c, np.int32)
        self.row_lo = np.empty(hp, np.int64)
        self.row_hi = np.empty(hp, np.int64)
