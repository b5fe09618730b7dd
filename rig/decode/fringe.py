"""Wrapped phase, average intensity and modulation from N >= 3 phase-shifted images.

Each camera pixel sees, in pattern ``k`` with the known phase shift ``delta_k``::

    I_k = A + B cos(Phi + delta_k) = A + (B cos Phi) cos(delta_k) - (B sin Phi) sin(delta_k)

that is ``I = M @ [A, B cos Phi, B sin Phi]`` with ``M = spec.shift_matrix()``
(N x 3). The least-squares solution for any N >= 3 known shifts (2 pi / 3
steps, pi / 2 steps, ...) is ``P @ I`` with the pseudo-inverse ``P`` of ``M``,
computed once. From it:

* wrapped phase ``phi = atan2(B sin Phi, B cos Phi)``, in [-pi, pi) rad;
* average intensity ``A`` (DN) and modulation ``B`` (DN);
* data modulation ``B / A`` (Zhang & Huang's ratio; the marker lowers it);
* the fringe-free texture ``A + B``: the image a full-white projection
  would give, since the patterns span ``offset +- modulation`` and the default
  ``offset + modulation = 1`` is full white (with other levels it is the image
  under a uniform ``offset + modulation`` projection).

The noise of the phase for three equal steps is ``sqrt(2/3) sigma / B``
(``sigma`` the camera noise in DN). Pixels where any image reaches the
saturation level, or where ``B`` is below a minimum, are flagged: a clipped
sinusoid gives a biased phase, and a pixel without fringes has none.

References
----------
J. E. Greivenkamp, "Generalized data reduction for heterodyne interferometry",
Optical Engineering 23(4), 350-352 (1984): the least-squares phase for any
known shifts. S. Zhang and P. S. Huang, "High-resolution, real-time
three-dimensional shape measurement", Optical Engineering 45(12), 123601
(2006): three-step phase shifting at 2 pi / 3 steps, the texture and the data
modulation ``B / A``.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numba
import numpy as np

from rig.decode._kernels import fast_atan2
from rig.decode._workspace import Workspace
from rig.decode.errors import DecodeError

__all__ = [
    "FringeAnalysis",
    "analyze_fringes",
    "as_image_stack",
    "shift_pseudo_inverse",
    "default_saturation_level",
    "SUPPORTED_DTYPES",
]

#: Image dtypes the decoder accepts.
SUPPORTED_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32), np.dtype(np.float64))


class FringeAnalysis(NamedTuple):
    """Per-pixel fringe parameters of one set of images.

    Attributes
    ----------
    wrapped_phase : (H, W) float32, rad, in [-pi, pi)
    average : (H, W) float32, DN, ``A``
    modulation : (H, W) float32, DN, ``B >= 0``
    data_modulation : (H, W) float32, ``B / A`` (0 where ``A <= 0``)
    texture : (H, W) float32, DN, ``A + B`` (fringe-free image, as under full white)
    saturated : (H, W) bool, some image reaches the saturation level at this pixel
    valid : (H, W) bool, not saturated and ``B >= min_modulation``
    """

    wrapped_phase: np.ndarray
    average: np.ndarray
    modulation: np.ndarray
    data_modulation: np.ndarray
    texture: np.ndarray
    saturated: np.ndarray
    valid: np.ndarray


def default_saturation_level(dtype) -> float:
    """Saturation level of an image dtype: 255 for uint8, 65535 for uint16, none (inf) for floats."""
    dtype = np.dtype(dtype)
    if dtype == np.uint8:
        return 255.0
    if dtype == np.uint16:
        return 65535.0
    return math.inf


def shift_pseudo_inverse(shifts: Sequence[float]) -> np.ndarray:
    """(3, N) float64 pseudo-inverse of the shift matrix ``[1, cos d, -sin d]`` of ``shifts`` (rad)."""
    d = np.asarray(shifts, dtype=np.float64).ravel()
    if d.size < 3 or not np.all(np.isfinite(d)):
        raise DecodeError(f"shifts: expected at least 3 finite phase shifts (rad), got {np.asarray(shifts).tolist()}")
    m = np.stack([np.ones_like(d), np.cos(d), -np.sin(d)], axis=1)
    if np.linalg.matrix_rank(m, tol=1e-9) < 3:
        raise DecodeError(f"shifts: {d.tolist()} don't determine the phase (need 3 distinct shifts mod 2 pi)")
    return np.linalg.pinv(m)


def as_image_stack(images, n_images: int | None = None, name: str = "images") -> np.ndarray:
    """Validate a set of camera images and return it as one (N, H, W) array (no copy when possible).

    Parameters
    ----------
    images : (N, H, W) array or a sequence of N (H, W) arrays, all of one dtype
        among uint8, uint16, float32, float64.
    n_images : the number of images expected (the number of phase shifts), or None.

    Raises
    ------
    DecodeError
        Wrong number of images, images of different shapes or dtypes, an
        unsupported dtype, non-finite values in float images.
    """
    if isinstance(images, np.ndarray):
        if images.ndim != 3:
            raise DecodeError(f"{name}: expected an (N, H, W) array or a sequence of (H, W) images, "
                              f"got an array of shape {images.shape}")
        stack = images
        count = stack.shape[0]
    else:
        try:
            items = [np.asarray(im) for im in images]
        except TypeError as exc:
            raise DecodeError(f"{name}: expected a sequence of (H, W) images, got {type(images).__name__}") from exc
        count = len(items)
        if n_images is not None and count != n_images:
            raise DecodeError(f"{name}: expected {n_images} images (one per phase shift), got {count}")
        if count == 0:
            raise DecodeError(f"{name}: expected at least 3 images, got none")
        shapes = [im.shape for im in items]
        if any(len(s) != 2 for s in shapes):
            raise DecodeError(f"{name}: expected 2-D grayscale images (H, W), got shapes "
                              f"{', '.join(map(str, shapes))}")
        if len(set(shapes)) > 1:
            raise DecodeError(f"{name}: expected {count} arrays of the same shape, got shapes "
                              f"{', '.join(map(str, shapes))}")
        dtypes = [im.dtype for im in items]
        if len(set(dtypes)) > 1:
            raise DecodeError(f"{name}: expected images of one dtype, got {', '.join(map(str, dtypes))}")
        stack = np.stack(items)
    if n_images is not None and count != n_images:
        raise DecodeError(f"{name}: expected {n_images} images (one per phase shift), got {count}")
    if count < 3:
        raise DecodeError(f"{name}: expected at least 3 images, got {count}")
    if stack.dtype not in SUPPORTED_DTYPES:
        raise DecodeError(f"{name}: expected dtype uint8, uint16, float32 or float64, got {stack.dtype}")
    if stack.shape[1] < 3 or stack.shape[2] < 3:
        raise DecodeError(f"{name}: expected images of at least 3x3 pixels, got {stack.shape[2]}x{stack.shape[1]}")
    if stack.dtype.kind == "f" and not np.isfinite(stack).all():
        raise DecodeError(f"{name}: expected finite values, got NaN or infinity in the float images")
    return np.ascontiguousarray(stack)


@numba.njit(inline="always", cache=True)
def _row_span(val_row, sat_row, w, i, row_lo, row_hi):
    """Store the padded span of image row ``i`` from its flags (``row_lo[i + 1]`` > ``row_hi[i + 1]``:
    no valid pixel) and return (n_valid, n_saturated). Apart from the pixel loop, so that its float32
    arithmetic vectorizes at full width (int64 counters and min / max in it halved the vector width)."""
    first = w
    last = -1
    for j in range(w):
        if val_row[j]:
            first = j
            break
    for j in range(w - 1, first - 1, -1):
        if val_row[j]:
            last = j
            break
    n_valid = 0
    n_sat = 0
    for j in range(w):
        n_valid += val_row[j]
        n_sat += sat_row[j]
    row_lo[i + 1] = first + 1 if last >= 0 else w + 2
    row_hi[i + 1] = last + 1 if last >= 0 else w + 1
    return n_valid, n_sat


@numba.njit(inline="always", cache=True)
def _empty_padding_rows(row_lo, row_hi, h, w):
    """The padded span arrays' first and last rows (the padding): empty."""
    row_lo[0] = row_lo[h + 1] = w + 2
    row_hi[0] = row_hi[h + 1] = w + 1


@numba.njit(fastmath=True, cache=True, nogil=True)
def _fringe3_kernel(stack, pinv, min_b2, saturation, phi_pad, mod_pad, valid_pad, avg_pad, texture, row_lo, row_hi):
    """Three images: fused least squares, atan2, modulation, validity, and the span of valid pixels
    of each padded row (row_lo > row_hi: none). Returns (n_valid, n_saturated)."""
    _, h, w = stack.shape
    p00, p01, p02 = np.float32(pinv[0, 0]), np.float32(pinv[0, 1]), np.float32(pinv[0, 2])
    p10, p11, p12 = np.float32(pinv[1, 0]), np.float32(pinv[1, 1]), np.float32(pinv[1, 2])
    p20, p21, p22 = np.float32(pinv[2, 0]), np.float32(pinv[2, 1]), np.float32(pinv[2, 2])
    b2min = np.float32(min_b2)
    sat = np.float32(saturation)
    sat_row = np.empty(w, np.uint8)
    n_valid = 0
    n_sat = 0
    for i in range(h):
        phi_row = phi_pad[i + 1, 1:w + 1]
        mod_row = mod_pad[i + 1, 1:w + 1]
        val_row = valid_pad[i + 1, 1:w + 1]
        a_row = avg_pad[i + 1, 1:w + 1]
        t_row = texture[i]
        i0r = stack[0, i]
        i1r = stack[1, i]
        i2r = stack[2, i]
        for j in range(w):
            i0 = np.float32(i0r[j])
            i1 = np.float32(i1r[j])
            i2 = np.float32(i2r[j])
            a = p00 * i0 + p01 * i1 + p02 * i2
            c = p10 * i0 + p11 * i1 + p12 * i2
            s = p20 * i0 + p21 * i1 + p22 * i2
            b2 = c * c + s * s
            b = math.sqrt(b2)
            phi_row[j] = fast_atan2(s, c)
            mod_row[j] = b
            a_row[j] = a
            t_row[j] = a + b
            is_sat = max(i0, max(i1, i2)) >= sat
            val_row[j] = (b2 >= b2min) and not is_sat
            sat_row[j] = is_sat
        nv, ns = _row_span(val_row, sat_row, w, i, row_lo, row_hi)
        n_valid += nv
        n_sat += ns
    _empty_padding_rows(row_lo, row_hi, h, w)
    return n_valid, n_sat


@numba.njit(fastmath=True, cache=True, nogil=True)
def _fringe_n_kernel(stack, pinv, min_b2, saturation, phi_pad, mod_pad, valid_pad, avg_pad, texture, row_lo, row_hi):
    """Any number of images: as :func:`_fringe3_kernel`."""
    n, h, w = stack.shape
    b2min = np.float32(min_b2)
    sat = np.float32(saturation)
    p = pinv.astype(np.float32)
    sat_row = np.empty(w, np.uint8)
    n_valid = 0
    n_sat = 0
    for i in range(h):
        val_row = valid_pad[i + 1, 1:w + 1]
        for j in range(w):
            a = np.float32(0.0)
            c = np.float32(0.0)
            s = np.float32(0.0)
            mx = np.float32(-np.inf)
            for k in range(n):
                v = np.float32(stack[k, i, j])
                a += p[0, k] * v
                c += p[1, k] * v
                s += p[2, k] * v
                mx = max(mx, v)
            b2 = c * c + s * s
            b = math.sqrt(b2)
            phi_pad[i + 1, j + 1] = fast_atan2(s, c)
            mod_pad[i + 1, j + 1] = b
            avg_pad[i + 1, j + 1] = a
            texture[i, j] = a + b
            is_sat = mx >= sat
            val_row[j] = (b2 >= b2min) and not is_sat
            sat_row[j] = is_sat
        nv, ns = _row_span(val_row, sat_row, w, i, row_lo, row_hi)
        n_valid += nv
        n_sat += ns
    _empty_padding_rows(row_lo, row_hi, h, w)
    return n_valid, n_sat


class _PaddedFringes(NamedTuple):
    phi_pad: np.ndarray  # (H+2, W+2) float32, border 0
    mod_pad: np.ndarray  # (H+2, W+2) float32, border 0
    valid_pad: np.ndarray  # (H+2, W+2) uint8, border 0
    avg_pad: np.ndarray  # (H+2, W+2) float32, border 0
    texture: np.ndarray  # (H, W) float32
    n_valid: int
    n_saturated: int


def _padded_fringes(stack: np.ndarray, pinv: np.ndarray, min_modulation: float,
                    saturation_level: float, ws: Workspace | None = None) -> _PaddedFringes:
    """Run the fringe kernel on a validated (N, H, W) stack, into the padded arrays of ``ws``."""
    _, h, w = stack.shape
    if ws is None:
        ws = Workspace(h, w)
    phi_pad, mod_pad, valid_pad, avg_pad = ws.phi_pad, ws.mod_pad, ws.valid_pad, ws.avg_pad
    texture = np.empty((h, w), np.float32)
    kernel = _fringe3_kernel if stack.shape[0] == 3 else _fringe_n_kernel
    sat = min(float(saturation_level), float(np.finfo(np.float32).max))
    n_valid, n_sat = kernel(stack, np.ascontiguousarray(pinv, np.float64), float(min_modulation) ** 2, sat,
                            phi_pad, mod_pad, valid_pad, avg_pad, texture, ws.row_lo, ws.row_hi)
    return _PaddedFringes(phi_pad, mod_pad, valid_pad, avg_pad, texture, int(n_valid), int(n_sat))


def analyze_fringes(images, shifts: Sequence[float], *, min_modulation: float = 0.0,
                    saturation_level: float | None = None) -> FringeAnalysis:
    """Wrapped phase, average intensity, modulation and texture of N >= 3 phase-shifted images.

    Parameters
    ----------
    images : (N, H, W) array or sequence of N (H, W) arrays; uint8, uint16, float32 or float64 (DN)
    shifts : N phase shifts (rad), in the order of the images (``spec.shifts``)
    min_modulation : float, DN; pixels with ``B`` below it are not ``valid``
    saturation_level : float or None; DN at which the camera clips (default: 255 for
        uint8, 65535 for uint16, no check for floats)

    Returns
    -------
    FringeAnalysis

    Examples
    --------
    >>> import numpy as np
    >>> phase = np.linspace(-3, 3, 12).reshape(3, 4)
    >>> shifts = (0.0, np.pi / 2, np.pi)
    >>> images = [100 + 50 * np.cos(phase + d) for d in shifts]
    >>> bool(np.allclose(analyze_fringes(images, shifts).wrapped_phase, phase, atol=1e-4))
    True
    """
    pinv = shift_pseudo_inverse(shifts)
    stack = as_image_stack(images, n_images=pinv.shape[1])
    sat = default_saturation_level(stack.dtype) if saturation_level is None else float(saturation_level)
    if min_modulation < 0 or not np.isfinite(min_modulation):
        raise DecodeError(f"min_modulation: expected a finite value >= 0 (DN), got {min_modulation}")
    f = _padded_fringes(stack, pinv, min_modulation, sat)
    phi = f.phi_pad[1:-1, 1:-1].copy()
    mod = f.mod_pad[1:-1, 1:-1].copy()
    average = f.avg_pad[1:-1, 1:-1].copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(average > 0, mod / average, 0.0).astype(np.float32)
    saturated = (stack >= np.float32(min(sat, np.finfo(np.float32).max))).any(axis=0)
    return FringeAnalysis(wrapped_phase=phi, average=average, modulation=mod, data_modulation=ratio,
                          texture=f.texture, saturated=saturated, valid=f.valid_pad[1:-1, 1:-1].astype(bool))
