"""Small numba helpers shared by the decoder's kernels (inlined into them)."""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["fast_atan2", "wrap_angle", "TWO_PI", "PI"]

PI = np.float32(math.pi)
TWO_PI = np.float32(2 * math.pi)
_HALF_PI = np.float32(math.pi / 2)
_TINY = np.float32(1e-30)
# atan(a) ~ a * poly(a^2) on [0, 1], weighted least-squares fit: max error 1.7e-6 rad.
_A0 = np.float32(0.9999772195249813)
_A1 = np.float32(-0.33262282376515856)
_A2 = np.float32(0.19354031319815296)
_A3 = np.float32(-0.1164262757908384)
_A4 = np.float32(0.052647097189462456)
_A5 = np.float32(-0.011719028829751225)


@numba.njit(inline="always", fastmath=True, cache=True)
def fast_atan2(y, x):
    """atan2 in float32 to 2e-6 rad, branch-free so that loops vectorize; result in [-pi, pi]."""
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    mn = min(ax, ay)
    a = mn / max(mx, _TINY)
    s = a * a
    r = (((((_A5 * s + _A4) * s + _A3) * s + _A2) * s + _A1) * s + _A0) * a
    r = _HALF_PI - r if ay > ax else r
    r = PI - r if x < 0 else r
    r = -r if y < 0 else r
    return r


@numba.njit(inline="always", fastmath=True, cache=True)
def wrap_angle(d):
    """Wrap an angle difference to [-pi, pi) (float32)."""
    return d - TWO_PI * math.floor(d / TWO_PI + np.float32(0.5))
