"""The codes the unwrapping's kernels share: reliability buckets, edge steps, cut flags."""

from __future__ import annotations

import numpy as np

#: Number of reliability buckets of the growth queue.
N_BINS = 64
_INVALID = 255
_UNREL = 100  # kr / kd code of an unreliable edge
_PHASE_CUT = np.uint8(1)  # cut flag bits: the phase itself is discontinuous (jump, ordering)
_TEXTURE_CUT = np.uint8(2)  # only the shading steps
