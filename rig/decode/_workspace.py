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
        self.near_pad = np.empty((hp, wp), np.uint8)
        self.drop_pad = np.empty((hp, wp), np.uint8)
        self.lab_pad = np.empty((hp, wp), np.int32)
        self.comp_pad = np.zeros((hp, wp), np.int32)
        self.ord_pad = np.empty((hp, wp), np.int32)
        self.grown_pad = np.empty((hp, wp), np.uint8)
        self.depth = np.empty(n, np.uint8)
        self.queued = np.empty(n, np.uint8)
        self.nxt = np.empty(n, np.int32)
        self.rest = np.empty(n, np.int32)
        cap = n // 2 + 2
        self.parent = np.empty(cap, np.int32)
        self.offs = np.empty(cap, np.int32)
        self.label_size = np.empty(cap, np.int64)
        cap_c = max(4096, n // 16)
        self.c_p = np.empty(cap_c, np.int32)
        self.c_q = np.empty(cap_c, np.int32)
        self.row_lo = np.empty(hp, np.int64)
        self.row_hi = np.empty(hp, np.int64)
