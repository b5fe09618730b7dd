"""Phase smoothing: the camera's noise averaged out of the absolute phase by a local plane fit.

Each pixel's phase is read from its own three intensities, so its noise is the pixel's own: a
camera noise of ``sigma`` DN over a modulation ``B`` gives a phase noise of about
``sigma * sqrt(2 / 3) / B`` rad for three steps, and the neighbours' noise is independent. The
surface, on the other hand, is smooth over a few pixels (a 0.5 mm pixel on a face). So the phase of
every emitted point is replaced by the value at its centre of a plane fitted, by weighted least
squares, to the phases of its neighbours in a Gaussian window of ``sigma_px``. A plane (not a
mean) because the absolute phase rises by about 2 pi per fringe period across the image: a mean over
a window cut by a hole or a silhouette would shift by that slope times the window's off-centre
weight. Inside a surface the fit is a weighted mean of about ``4 pi sigma^2`` pixels' worth of
independent noise (20 at the decoder's 1.25 px), so the phase noise falls about fourfold there, less
at edges where fewer neighbours are left; detail finer than the window (about 3 mm on a face at
0.5 mm a pixel) is flattened, and a curved surface's phase is biased by its curvature times
``sigma^2 / 2``: on the project's own face, a phase RMS of 0.031 rad becomes 0.013 at 1 px, 0.016 at
1.5 px and 0.021 at 2 px, the larger windows losing more to the curvature than they gain on the noise.

A neighbour only counts if its phase lies within :data:`GATE_RAD` of the plane of the centre's own
gradient (from its nearest neighbours): the fit never averages across a step between two surfaces
(an occluding edge, a shadow's border), whatever their components. A pixel with too few neighbours
keeps its own phase.

Where a pixel's whole window is emitted and holds no such step (most of a face), the weights are
symmetric about it, the plane's slope drops out and its value is the window's weighted mean: one
separable Gaussian filter (OpenCV) gives it. Only the pixels near a hole, an edge or a step take the
full fit, pixel by pixel.
"""

from __future__ import annotations

import math

import cv2
import numba
import numpy as np

__all__ = ["smooth_phase", "GATE_RAD", "MIN_NEIGHBOURS"]

#: the largest distance (rad) of a neighbour's phase from the centre's tangent plane for it to count
#: (about 20 times the phase noise of a well-lit pixel; a step between surfaces is larger)
GATE_RAD = 1.0
#: the fewest neighbours (the centre included) a plane is fitted to; fewer, and the phase is kept
MIN_NEIGHBOURS = 6


@numba.njit(inline="always", cache=True, nogil=True)
def _slope(absolute, mask, i, j, di, dj):
    """The phase's change per pixel at (i, j) along (di, dj): central, one-sided, or 0 with neither neighbour
    emitted."""
    h, w = mask.shape
    i0, j0, i1, j1 = i - di, j - dj, i + di, j + dj
    lo = 0 <= i0 < h and 0 <= j0 < w and mask[i0, j0]
    hi = 0 <= i1 < h and 0 <= j1 < w and mask[i1, j1]
    if lo and hi:
        return 0.5 * (absolute[i1, j1] - absolute[i0, j0])
    if hi:
        return absolute[i1, j1] - absolute[i, j]
    if lo:
        return absolute[i, j] - absolute[i0, j0]
    return 0.0


@numba.njit(cache=True, nogil=True)
def _plane_fit_kernel(absolute, mask, todo, weights, radius, gate, min_count, out):
    """``out`` = the plane-fit phase at the ``todo`` pixels (emitted ones; the kernel of :func:`smooth_phase`)."""
    h, w = mask.shape
    for i in range(h):
        for j in range(w):
            if not todo[i, j]:
                continue
            c = absolute[i, j]
            gx = _slope(absolute, mask, i, j, 0, 1)
            gy = _slope(absolute, mask, i, j, 1, 0)
            s0 = sx = sy = sxx = syy = sxy = b0 = bx = by = 0.0
            count = 0
            for di in range(-radius, radius + 1):
                ii = i + di
                if ii < 0 or ii >= h:
                    continue
                for dj in range(-radius, radius + 1):
                    jj = j + dj
                    if jj < 0 or jj >= w or not mask[ii, jj]:
                        continue
                    r = absolute[ii, jj] - c  # relative to the centre: small numbers, no cancellation
                    if abs(r - gx * dj - gy * di) > gate:
                        continue
                    g = weights[di + radius, dj + radius]
                    s0 += g
                    sx += g * dj
                    sy += g * di
                    sxx += g * dj * dj
                    syy += g * di * di
                    sxy += g * dj * di
                    b0 += g * r
                    bx += g * r * dj
                    by += g * r * di
                    count += 1
            if count < min_count:
                out[i, j] = c
                continue
            # the plane's value at the centre: [s0 sx sy; sx sxx sxy; sy sxy syy] [a bx by]' = [b0 bx by]'
            m00 = sxx * syy - sxy * sxy
            m01 = sy * sxy - sx * syy
            m02 = sx * sxy - sy * sxx
            det = s0 * m00 + sx * m01 + sy * m02
            if not abs(det) > 1e-9 * s0 * s0 * s0:
                out[i, j] = c
                continue
            out[i, j] = c + (b0 * m00 + bx * m01 + by * m02) / det


def smooth_phase(absolute: np.ndarray, mask: np.ndarray, sigma_px: float, *, gate_rad: float = GATE_RAD,
                 min_neighbours: int = MIN_NEIGHBOURS) -> np.ndarray:
    """The absolute phase of the emitted pixels, each the centre value of a plane fitted to its
    neighbours (module docstring).

    Parameters
    ----------
    absolute : (H, W) float32 or float64, rad, absolute phase (anything where ``mask`` is False)
    mask : (H, W) bool, the emitted pixels: only they are fitted, and only they count
    sigma_px : float > 0, the Gaussian window's sigma in pixels (radius ``ceil(2 sigma)``)
    gate_rad : float > 0, see :data:`GATE_RAD`
    min_neighbours : int >= 3, see :data:`MIN_NEIGHBOURS`

    Returns
    -------
    (H, W) array of ``absolute``'s dtype: the fitted phase where ``mask``, ``absolute`` elsewhere.
    """
    if not sigma_px > 0 or not math.isfinite(sigma_px):
        raise ValueError(f"sigma_px: expected a positive number of pixels, got {sigma_px!r}")
    if min_neighbours < 3:
        raise ValueError(f"min_neighbours: expected at least 3 (a plane has three unknowns), got {min_neighbours}")
    absolute = np.asarray(absolute)
    mask = np.asarray(mask, np.bool_)
    if absolute.shape != mask.shape or absolute.ndim != 2:
        raise ValueError(f"absolute, mask: expected two (H, W) arrays of one shape, got {absolute.shape} "
                         f"and {mask.shape}")
    radius = max(1, math.ceil(2.0 * sigma_px))
    d = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-d ** 2 / (2.0 * sigma_px ** 2))
    g /= g.sum()
    out = absolute.copy()
    interior = _step_free_interior(absolute, mask, radius, gate_rad)
    if interior.any():
        ref = float(np.mean(absolute[interior]))  # small numbers for the float32 filter
        rel = np.where(mask, absolute - ref, 0.0).astype(np.float32)
        mean = cv2.sepFilter2D(rel, cv2.CV_32F, g.astype(np.float32), g.astype(np.float32),
                               borderType=cv2.BORDER_CONSTANT)
        out[interior] = mean[interior] + ref
    _plane_fit_kernel(absolute, mask, mask & ~interior, np.outer(g, g), radius, float(gate_rad),
                      int(min_neighbours), out)
    return out


@numba.njit(cache=True, nogil=True)
def _step_kernel(absolute, mask, gate, good):
    """``good`` = the emitted pixels on no step: no emitted 4-neighbour whose difference departs by
    more than ``gate`` from the difference on the pixel's other side (a second difference: the
    fringes' slope drops out)."""
    h, w = mask.shape
    for i in range(h):
        for j in range(w):
            good[i, j] = mask[i, j]
    for i in range(h):
        for j in range(w - 1):
            if not (mask[i, j] and mask[i, j + 1]):
                continue
            d = absolute[i, j + 1] - absolute[i, j]
            if (j > 0 and mask[i, j - 1] and abs(d - (absolute[i, j] - absolute[i, j - 1])) > gate) or \
                    (j + 2 < w and mask[i, j + 2] and abs(d - (absolute[i, j + 2] - absolute[i, j + 1])) > gate):
                good[i, j] = False
                good[i, j + 1] = False
    for i in range(h - 1):
        for j in range(w):
            if not (mask[i, j] and mask[i + 1, j]):
                continue
            d = absolute[i + 1, j] - absolute[i, j]
            if (i > 0 and mask[i - 1, j] and abs(d - (absolute[i, j] - absolute[i - 1, j])) > gate) or \
                    (i + 2 < h and mask[i + 2, j] and abs(d - (absolute[i + 2, j] - absolute[i + 1, j])) > gate):
                good[i, j] = False
                good[i + 1, j] = False


def _step_free_interior(absolute: np.ndarray, mask: np.ndarray, radius: int, gate_rad: float) -> np.ndarray:
    """The emitted pixels whose whole window (``2 radius + 1`` square) is emitted and on no step
    (:func:`_step_kernel`)."""
    good = np.empty(mask.shape, np.uint8)
    _step_kernel(absolute, mask, float(gate_rad), good.view(np.bool_))
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.erode(good, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0).view(np.bool_)
