"""Phase-error compensation: the look-up table of Zhang & Yau, and the projector's gamma.

A real projector's response to its pattern levels is not linear (gamma), so the
fringes it throws are not sinusoids. Three-step phase shifting then measures
``phi = Phi + e(Phi)``: the harmonics of the fringe alias into a periodic
error, for three equal steps mostly ``sin 3 Phi`` and ``sin 6 Phi`` of a
tenth of a radian or more. The error depends on the measured phase alone
(the harmonics scale with the fringe, whatever the albedo and the room
light), so a table of it, built once from captures of a flat board, corrects
every later capture (Zhang & Yau 2007, see References):

1. capture the board; its wrapped phase ``phi`` and a reference ``Phi``:
   a smooth fit of the board's own unwrapped phase (:func:`plane_reference_phase`,
   the ripple averages out of a low-order polynomial), a phase from many more
   steps, or the simulator's truth;
2. :func:`build_phase_error_table`: the mean of ``wrap(phi - Phi)`` in each of
   ``N`` bins of the *measured* phase ``phi`` (so that the table is looked up
   with what a later capture measures);
3. :func:`correct_phase`: ``phi - e(phi)``, ``e`` linearly interpolated
   between the bin centres (periodic).

The table holds for the shifts it was built with (stored beside it). It is
stored with the calibration (``phase_lut``, ``phase_lut_shifts``,
``projector_gamma``: :meth:`PhaseErrorCalibration.apply_to`, then
``save_calibration``), and :class:`rig.decode.Decoder` applies it to every set
(``phase_correction="table"``, the default when the calibration has one, one
pass in the fringe stage; ``"fitted"`` adds the amplitude fit below, a least
squares problem per set, many times slower).

**Amplitude.** The harmonics the camera sees are weakened by the projector's
defocus, so a board at another depth than the scene has the same error
*shape* with another amplitude (on the CPSD captures, the bust's error is
about 0.75 times the plane's). :func:`fit_table_scale` fits that amplitude on
the capture itself: the scale ``s`` (per window of pixels) that makes
``phi - s e(phi)`` smoothest, by linear least squares on the second
differences of the phase along rows and columns, which the ripple (a period
of a third or a sixth of a fringe) dominates over the surface's own
curvature.

**Texture.** The fringe-free texture ``A + B`` is the full-white image only
for sinusoidal fringes. With the response ``E(p) = p ** gamma`` (``p`` the
pattern level, fraction of full scale), each pixel sees
``I_k = c0 + c1 E(p_k)`` and under full white ``c0 + c1``;
:func:`fit_projector_gamma` fits ``gamma`` to the board's captures (a
per-pixel linear fit of ``c0, c1`` for each trial ``gamma``), and
:func:`texture_gain_table` gives ``T(phi)`` with ``texture = A + B T(phi)``
(1 for ``gamma = 1`` and the default levels).

References
----------
S. Zhang and S.-T. Yau, "Generic nonsinusoidal phase error correction for
three-dimensional shape measurement using a digital video projector", Applied
Optics 46(1), 36-43 (2007): the table of the phase error against the measured
phase (the amplitude fit and the texture gain are additions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import cv2
import numba
import numpy as np

from rig.calibration import Calibration
from rig.decode.errors import DecodeError
from rig.decode.fringe import analyze_fringes, shift_pseudo_inverse
from rig.decode.unwrap import UnwrapSettings, unwrap_phase
from rig.patterns import PatternSpec

__all__ = [
    "PhaseErrorTable",
    "build_phase_error_table",
    "correct_phase",
    "fit_table_scale",
    "plane_reference_phase",
    "fit_projector_gamma",
    "GammaFit",
    "texture_gain_table",
    "correct_texture",
    "PhaseErrorCalibration",
    "calibrate_phase_error",
    "phase_error_table_of",
]

_TWO_PI = 2 * math.pi
#: Largest table entry accepted, rad: a larger "error" is a wrong reference, not a gamma.
MAX_TABLE_ERROR = 1.0


def _wrap(x):
    return (np.asarray(x) + np.pi) % _TWO_PI - np.pi


def _periodic_interp(values: np.ndarray, wrapped_phase) -> np.ndarray:
    """Linear interpolation of per-bin ``values`` (bin i centred at -pi + (i + 0.5) 2 pi / N), periodic."""
    phi = np.asarray(wrapped_phase, np.float64)
    n = values.size
    x = (phi + np.pi) * (n / _TWO_PI) - 0.5
    i0 = np.floor(x)
    f = x - i0
    i0 = i0.astype(np.int64) % n
    return (1 - f) * values[i0] + f * values[(i0 + 1) % n]


@numba.njit(inline="always", cache=True)
def _periodic_index(k, n):
    """``k % n`` (n > 0) without an integer division where ``k`` is within one period of [0, n)."""
    if k < 0:
        k += n
    elif k >= n:
        k -= n
    if k < 0 or k >= n:
        k = k % n
    return k


@numba.njit(fastmath=True, cache=True, nogil=True)
def _correct_kernel(phi_pad, avg_pad, mod_pad, row_lo, row_hi, error, scale, gain, texture):
    """In place on the decoder's padded phase, over each row's span of usable pixels: ``phi - s e(phi)``
    (periodic linear interpolation, wrapped to [-pi, pi)), ``s`` = ``scale[0, 0]`` for a (1, 1)
    ``scale``, else ``scale[i, j]`` (unpadded); with ``gain`` (non-empty) also
    ``texture = A + B T(phi)`` at the corrected phase (``texture`` unpadded).

    Speed: the tables are read from float32 copies with their first entry repeated at the end (the
    bin after the last is the first), bin indices wrap without an integer division and the floors
    are float ``np.floor`` (``math.floor``'s int and two 64-bit divisions a look-up make the kernel
    several times slower); the arithmetic is the same, bit for bit."""
    hp, wp = phi_pad.shape
    n = error.size
    ng = gain.size
    two_pi = np.float32(2 * math.pi)
    two_pi_64 = np.float64(two_pi)
    pi = np.float32(math.pi)
    pi_64 = np.float64(pi)
    inv = np.float32(n / (2 * math.pi))
    inv_g_64 = np.float64(np.float32(ng / (2 * math.pi)) if ng > 0 else np.float32(0.0))
    per_pixel = scale.shape[0] > 1
    sc = np.float32(scale[0, 0])
    err = np.empty(n + 1, np.float32)
    for m in range(n):
        err[m] = np.float32(error[m])
    err[n] = err[0]
    gn = np.empty(ng + 1, np.float32)
    for m in range(ng):
        gn[m] = np.float32(gain[m])
    gn[ng] = gn[0] if ng > 0 else np.float32(0.0)
    for i in range(1, hp - 1):
        ja = max(row_lo[i], 1)
        jb = min(row_hi[i], wp - 2)
        for j in range(ja, jb + 1):
            p = phi_pad[i, j]
            x = (p + pi) * inv - np.float32(0.5)
            fk = np.floor(x)
            f = x - fk
            k0 = _periodic_index(int(fk), n)
            e = (np.float32(1.0) - f) * err[k0] + f * err[k0 + 1]
            if per_pixel:
                sc = np.float32(scale[i - 1, j - 1])
            q32 = p - sc * e
            q = np.float64(q32) - two_pi_64 * np.float64(np.floor((q32 + pi) / two_pi))  # float64, as it was
            phi_pad[i, j] = q
            if ng > 0:
                x64 = (q + pi_64) * inv_g_64 - 0.5
                fk64 = np.floor(x64)
                f64 = x64 - fk64
                k0 = _periodic_index(int(fk64), ng)
                t = (1.0 - f64) * gn[k0] + f64 * gn[k0 + 1]
                texture[i - 1, j - 1] = avg_pad[i, j] + mod_pad[i, j] * t


@dataclass(frozen=True)
class PhaseErrorTable:
    """Mean phase error of a three-step (or N-step) set, per bin of the measured wrapped phase.

    Attributes
    ----------
    error : (N,) float64, rad; ``error[i]`` is the mean of ``wrap(measured - true)`` over the
        pixels whose measured wrapped phase falls in bin ``i``, centred at
        ``-pi + (i + 0.5) * 2 pi / N``
    shifts : (K,) float64, rad, the phase shifts of the sets the table was built from (it holds
        for those only)
    """

    error: np.ndarray
    shifts: np.ndarray

    def __post_init__(self) -> None:
        error = np.asarray(self.error, np.float64).ravel().copy()
        shifts = np.asarray(self.shifts, np.float64).ravel().copy()
        if error.size < 8 or not np.all(np.isfinite(error)):
            raise DecodeError(f"error: expected at least 8 finite values (rad), got {error.size} values"
                              f"{'' if np.all(np.isfinite(error)) else ' with NaN or infinity'}")
        if np.max(np.abs(error)) > MAX_TABLE_ERROR:
            raise DecodeError(f"error: expected phase errors within +-{MAX_TABLE_ERROR} rad, got up to "
                              f"{np.max(np.abs(error)):.3g} rad")
        if shifts.size < 3 or not np.all(np.isfinite(shifts)):
            raise DecodeError(f"shifts: expected at least 3 finite phase shifts (rad), got {shifts.tolist()}")
        error.setflags(write=False)
        shifts.setflags(write=False)
        object.__setattr__(self, "error", error)
        object.__setattr__(self, "shifts", shifts)

    @property
    def n_bins(self) -> int:
        return int(self.error.size)

    def error_at(self, wrapped_phase) -> np.ndarray:
        """The table's error (rad) at ``wrapped_phase`` (any shape, rad), periodic linear interpolation."""
        return _periodic_interp(self.error, wrapped_phase)

    def matches(self, shifts: Sequence[float], tol: float = 1e-6) -> bool:
        """True when ``shifts`` (rad) are the table's shifts (modulo 2 pi)."""
        s = np.asarray(shifts, np.float64).ravel()
        return s.size == self.shifts.size and bool(np.all(np.abs(_wrap(s - self.shifts)) <= tol))


def phase_error_table_of(calibration: Calibration) -> PhaseErrorTable | None:
    """The table stored with a calibration (keys ``phase_lut``, ``phase_lut_shifts``), or None."""
    if calibration.phase_lut is None:
        return None
    return PhaseErrorTable(calibration.phase_lut, calibration.phase_lut_shifts)


def build_phase_error_table(wrapped_phase, reference_phase, valid, shifts: Sequence[float], *,
                            n_bins: int = 128, min_per_bin: int = 20) -> PhaseErrorTable:
    """Bin the phase error of flat-board captures by the measured wrapped phase (Zhang & Yau 2007).

    Parameters
    ----------
    wrapped_phase : (H, W) or (M, H, W) float, rad, the measured wrapped phase of M board captures
    reference_phase : same shape, rad, the true phase (absolute or wrapped: only its value
        modulo 2 pi counts); NaN where unknown
    valid : same shape, bool, pixels to use
    shifts : the phase shifts (rad) the captures were taken with
    n_bins : int >= 8, bins over [-pi, pi)
    min_per_bin : int, fewest pixels per bin

    Raises
    ------
    DecodeError
        Mismatched shapes, too few pixels in some bin, or errors beyond ``MAX_TABLE_ERROR``
        (the reference is not the captures' phase).
    """
    phi = np.asarray(wrapped_phase, np.float64)
    ref = np.asarray(reference_phase, np.float64)
    valid = np.asarray(valid, bool)
    if phi.shape != ref.shape or phi.shape != valid.shape or phi.ndim not in (2, 3):
        raise DecodeError(f"wrapped_phase, reference_phase, valid: expected arrays of one (H, W) or (M, H, W) "
                          f"shape, got {phi.shape}, {ref.shape}, {valid.shape}")
    if not (isinstance(n_bins, (int, np.integer)) and n_bins >= 8):
        raise DecodeError(f"n_bins: expected an integer >= 8, got {n_bins!r}")
    use = valid & np.isfinite(phi) & np.isfinite(ref)
    p = phi[use]
    e = _wrap(p - ref[use])
    idx = np.floor((p + np.pi) * (n_bins / _TWO_PI)).astype(np.int64) % n_bins
    counts = np.bincount(idx, minlength=n_bins)
    if counts.min() < min_per_bin:
        raise DecodeError(f"wrapped_phase: expected at least {min_per_bin} valid pixels in each of the {n_bins} "
                          f"phase bins, got {int(counts.min())} in the emptiest (too few board pixels, "
                          "or the valid mask is wrong)")
    # circular mean per bin (robust to a few errors near +-pi)
    c = np.bincount(idx, weights=np.cos(e), minlength=n_bins)
    s = np.bincount(idx, weights=np.sin(e), minlength=n_bins)
    return PhaseErrorTable(np.arctan2(s, c), np.asarray(shifts, np.float64))


def correct_phase(wrapped_phase, table: PhaseErrorTable, scale=1.0) -> np.ndarray:
    """``wrap(phi - scale * e(phi))``: the wrapped phase with the table's error taken out.

    Parameters
    ----------
    wrapped_phase : (H, W) float, rad
    table : PhaseErrorTable
    scale : float or (H, W) float, amplitude of the table (1: as built; see :func:`fit_table_scale`)

    Returns
    -------
    (H, W) float32, rad, in [-pi, pi)
    """
    phi = np.asarray(wrapped_phase, np.float64)
    out = _wrap(phi - np.asarray(scale, np.float64) * table.error_at(phi))
    return out.astype(np.float32)


@numba.njit(fastmath=True, cache=True, nogil=True)
def _scale_terms_kernel(phi, valid, error, step, axis, max_curvature, num, den):
    """Add ``D * D_e`` and ``D_e^2`` to ``num`` / ``den`` (float64, (H, W)), with ``D`` the wrapped second
    difference of ``phi`` at ``step`` pixels along ``axis`` and ``D_e`` that of ``error``, where the three
    pixels are valid and ``|D| <= max_curvature``."""
    h, w = phi.shape
    two_pi = 2 * math.pi
    di = step if axis == 0 else 0
    dj = step if axis == 1 else 0
    for i in range(di, h - di):
        for j in range(dj, w - dj):
            if not (valid[i, j] and valid[i - di, j - dj] and valid[i + di, j + dj]):
                continue
            p0 = phi[i, j]
            a = phi[i + di, j + dj] - p0
            b = p0 - phi[i - di, j - dj]
            a -= two_pi * math.floor(a / two_pi + 0.5)
            b -= two_pi * math.floor(b / two_pi + 0.5)
            d = a - b
            if abs(d) > max_curvature:
                continue
            de = error[i + di, j + dj] - 2 * error[i, j] + error[i - di, j - dj]
            num[i, j] += d * de
            den[i, j] += de * de


def _ripple_step(phi: np.ndarray, valid: np.ndarray, axis: int) -> int:
    """Stencil step (pixels) along ``axis`` at which the table's third-harmonic ripple gives the largest
    second difference (a sixth of the fringe period along that axis); 0 when the fringes run along it."""
    # one pixel in 16 is enough for the median slope
    if axis == 0:
        step, ok = phi[1::4, ::4] - phi[0:-1:4, ::4], valid[1::4, ::4] & valid[0:-1:4, ::4]
    else:
        step, ok = phi[::4, 1::4] - phi[::4, 0:-1:4], valid[::4, 1::4] & valid[::4, 0:-1:4]
    step = np.abs(_wrap(step))[ok]
    if step.size < 100:
        return 0
    slope = float(np.median(step))
    if slope < 0.05:
        return 0
    return int(min(max(round(math.pi / (3 * slope)), 1), 16))


def fit_table_scale(wrapped_phase, valid, table: PhaseErrorTable, *, window: int | None = 61,
                    max_curvature: float = 1.0, bounds: tuple[float, float] = (0.0, 2.0)):
    """Fit the table's amplitude on one capture: the ``s`` that makes ``phi - s e(phi)`` smoothest.

    The second differences ``D`` of the wrapped phase along rows and columns are
    ``D_true + D_ripple``; the ripple's are ``s D_e`` with ``D_e`` those of ``e(phi)``, so
    ``s = sum(D D_e) / sum(D_e^2)`` by least squares (the surface's own curvature and the
    noise are uncorrelated with the ripple). Pixels whose ``|D|`` exceeds ``max_curvature``
    (discontinuities) are left out.

    Parameters
    ----------
    wrapped_phase : (H, W) float, rad
    valid : (H, W) bool
    table : PhaseErrorTable
    window : int or None, pixels; odd side of the square window of the local fit (None: one
        scale for the whole image). Windows with too little signal take the global scale.
    max_curvature : float, rad
    bounds : (low, high), the scale is clipped to this range

    Returns
    -------
    float (``window=None``) or (H, W) float32 map of the scale.
    """
    phi = np.asarray(wrapped_phase, np.float64)
    valid = np.asarray(valid, bool)
    if phi.ndim != 2 or valid.shape != phi.shape:
        raise DecodeError(f"wrapped_phase, valid: expected two (H, W) arrays of one shape, got {phi.shape}, "
                          f"{valid.shape}")
    if window is not None and not (isinstance(window, (int, np.integer)) and window >= 3):
        raise DecodeError(f"window: expected an odd number of pixels >= 3 or None, got {window!r}")
    e = table.error_at(phi)
    num = np.zeros_like(phi)
    den = np.zeros_like(phi)
    for axis in (0, 1):
        step = _ripple_step(phi, valid, axis)
        if step:
            _scale_terms_kernel(phi, valid, e, step, axis, float(max_curvature), num, den)
    total = float(den.sum())
    if total <= 0:
        raise DecodeError("wrapped_phase: no valid pixel with valid neighbours to fit the table's scale on")
    s_global = float(np.clip(num.sum() / total, *bounds))
    if window is None:
        return s_global
    w = int(window) | 1
    num_l = cv2.boxFilter(num, -1, (w, w), normalize=False, borderType=cv2.BORDER_CONSTANT)
    den_l = cv2.boxFilter(den, -1, (w, w), normalize=False, borderType=cv2.BORDER_CONSTANT)
    # a window needs the ripple's signal of about a tenth of its area to be fitted on its own
    enough = den_l > 0.1 * (w * w) * (total / max(int(valid.sum()), 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(enough, num_l / den_l, s_global)
    return np.clip(s, *bounds).astype(np.float32)


def plane_reference_phase(wrapped_phase, valid, *, degree: int = 4,
                          settings: UnwrapSettings = UnwrapSettings()) -> np.ndarray:
    """A flat board's reference phase from its own wrapped phase: a smooth fit (Zhang & Yau 2007).

    The largest unwrapped component is fitted by a 2-D polynomial of ``degree`` in the pixel
    coordinates (least squares); the gamma ripple, a few pixels in period, averages out of it.

    Parameters
    ----------
    wrapped_phase : (H, W) float, rad
    valid : (H, W) bool
    degree : int, 1..8

    Returns
    -------
    (H, W) float64, rad: the fitted (unwrapped) phase on the largest component, NaN elsewhere.
    """
    phi = np.asarray(wrapped_phase, np.float64)
    if not (isinstance(degree, (int, np.integer)) and 1 <= degree <= 8):
        raise DecodeError(f"degree: expected an integer in 1..8, got {degree!r}")
    result = unwrap_phase(phi.astype(np.float32), valid, ordering=0, settings=settings)
    board = result.labels == 1
    if board.sum() < 10 * (degree + 1) ** 2:
        raise DecodeError(f"wrapped_phase: the board's largest unwrapped region has {int(board.sum())} pixels, "
                          "too few to fit its phase")
    unwrapped = phi + _TWO_PI * result.fringe_order
    h, w = phi.shape
    rows, cols = np.nonzero(board)
    x = (cols - 0.5 * (w - 1)) / (0.5 * w)
    y = (rows - 0.5 * (h - 1)) / (0.5 * h)
    powers = [(i, j) for i in range(degree + 1) for j in range(degree + 1 - i)]
    design = np.stack([x ** i * y ** j for i, j in powers], axis=1)
    coef, *_ = np.linalg.lstsq(design, unwrapped[board], rcond=None)
    # one pass without the worst outliers (mixed pixels at the board's edge)
    resid = design @ coef - unwrapped[board]
    keep = np.abs(resid) < max(4 * np.std(resid), 0.3)
    coef, *_ = np.linalg.lstsq(design[keep], unwrapped[board][keep], rcond=None)
    out = np.full((h, w), np.nan)
    out[board] = design @ coef
    return out


class GammaFit(NamedTuple):
    """The projector's response ``E(p) = p ** gamma`` fitted to board captures.

    Attributes
    ----------
    gamma : float
    rms_residual : float, DN, of the per-pixel fit ``I_k = c0 + c1 E(p_k)`` at ``gamma``
    rms_residual_linear : float, DN, the same at ``gamma = 1``
    n_pixels : int, pixels used
    """

    gamma: float
    rms_residual: float
    rms_residual_linear: float
    n_pixels: int


def _pattern_levels(phase: np.ndarray, spec: PatternSpec) -> np.ndarray:
    """(N, M) pattern levels (fraction of full scale) at true phases ``phase`` (M,), quantized as projected."""
    levels = 2 ** spec.bit_depth - 1
    d = np.asarray(spec.shifts, np.float64)[:, None]
    p = np.clip(np.rint((spec.offset + spec.modulation * np.cos(phase[None, :] + d)) * levels), 0, levels)
    return np.rint(p * (255 / levels)) / 255.0


def fit_projector_gamma(images, phase, valid, spec: PatternSpec, *, bounds: tuple[float, float] = (0.3, 5.0),
                        max_pixels: int = 200_000, rng=0) -> GammaFit:
    """Fit the projector's gamma to the captures of a board whose true phase is known.

    Each pixel sees ``I_k = c0 + c1 E(p_k)`` with ``p_k`` the pattern level of shift ``k`` at
    its phase (``c0``: room light and black level; ``c1``: albedo and shading); for a trial
    ``gamma`` the per-pixel least squares of ``c0, c1`` leaves a residual, whose sum over the
    pixels is minimized (bounded scalar search).

    Parameters
    ----------
    images : (N, H, W) array, DN, one set of the board in projection order (``spec.shifts``)
    phase : (H, W) float, rad, its true (or reference) phase
    valid : (H, W) bool, pixels to use (not saturated, modulated)
    spec : PatternSpec of the set (levels, shifts, bit depth)
    max_pixels : int, a random subset of at most this many pixels is used
    rng : seed or Generator of that subset

    Returns
    -------
    GammaFit
    """
    from scipy.optimize import minimize_scalar

    stack = np.asarray(images, np.float64)
    phase = np.asarray(phase, np.float64)
    valid = np.asarray(valid, bool)
    if stack.ndim != 3 or stack.shape[0] != spec.n_patterns or stack.shape[1:] != phase.shape \
            or valid.shape != phase.shape:
        raise DecodeError(f"images, phase, valid: expected ({spec.n_patterns}, H, W), (H, W), (H, W), got "
                          f"{stack.shape}, {phase.shape}, {valid.shape}")
    use = np.flatnonzero((valid & np.isfinite(phase)).ravel())
    if use.size < 100:
        raise DecodeError(f"valid: expected at least 100 usable pixels to fit the gamma, got {use.size}")
    rng = np.random.default_rng(rng)
    if use.size > max_pixels:
        use = rng.choice(use, max_pixels, replace=False)
    intensity = stack.reshape(stack.shape[0], -1)[:, use]
    p = _pattern_levels(phase.ravel()[use], spec)
    ic = intensity - intensity.mean(axis=0)

    def residual(gamma: float) -> float:
        e = p ** gamma
        ec = e - e.mean(axis=0)
        c1 = (ec * ic).sum(axis=0) / np.maximum((ec * ec).sum(axis=0), 1e-12)
        return float(np.mean((ic - c1 * ec) ** 2))

    best = minimize_scalar(residual, bounds=bounds, method="bounded", options={"xatol": 1e-4})
    gamma = float(best.x)
    return GammaFit(gamma=gamma, rms_residual=math.sqrt(residual(gamma)),
                    rms_residual_linear=math.sqrt(residual(1.0)), n_pixels=int(use.size))


def texture_gain_table(gamma: float, spec: PatternSpec, n_bins: int = 256) -> np.ndarray:
    """``T`` at the bin centres of the wrapped phase, with ``texture = A + B T(phi)`` the full-white image.

    For ``E(p) = p ** gamma``: ``A = c0 + c1 mean_k E_k`` and ``B = c1 B_E`` (``B_E`` the
    N-step modulation of the ``E_k``), so ``c0 + c1 = A + B (1 - mean_k E_k) / B_E``.

    Returns
    -------
    (n_bins,) float64, bin ``i`` centred at ``-pi + (i + 0.5) 2 pi / n_bins``.
    """
    if not (gamma > 0 and math.isfinite(gamma)):
        raise DecodeError(f"gamma: expected a positive finite exponent, got {gamma}")
    centres = -np.pi + (np.arange(n_bins) + 0.5) * (_TWO_PI / n_bins)
    d = np.asarray(spec.shifts, np.float64)[:, None]
    e = np.clip(spec.offset + spec.modulation * np.cos(centres[None, :] + d), 0, 1) ** gamma
    a, c, s = shift_pseudo_inverse(spec.shifts) @ e
    return (1.0 - a) / np.hypot(c, s)


def correct_texture(average, modulation, wrapped_phase, gain_table: np.ndarray) -> np.ndarray:
    """``A + B T(phi)`` (float32, DN): the full-white texture of a set, ``T`` from :func:`texture_gain_table`."""
    gain = _periodic_interp(np.asarray(gain_table, np.float64).ravel(), wrapped_phase)
    return (np.asarray(average, np.float64) + np.asarray(modulation, np.float64) * gain).astype(np.float32)


class PhaseErrorCalibration(NamedTuple):
    """What :func:`calibrate_phase_error` measured on the board captures.

    Attributes
    ----------
    table : PhaseErrorTable
    gamma : GammaFit of the projector's response
    rms_before : float, rad, phase error against the reference without the table
    rms_after : float, rad, with the table (on the same captures)
    n_pixels : int, board pixels used
    """

    table: PhaseErrorTable
    gamma: GammaFit
    rms_before: float
    rms_after: float
    n_pixels: int

    def apply_to(self, calibration: Calibration) -> Calibration:
        """``calibration`` with the table and the gamma (written by save_calibration)."""
        return calibration.replace(phase_lut=self.table.error, phase_lut_shifts=self.table.shifts,
                                   projector_gamma=self.gamma.gamma)


def calibrate_phase_error(captures, spec: PatternSpec, *, reference_phases=None, n_bins: int = 128,
                          min_modulation: float = 10.0, degree: int = 4) -> PhaseErrorCalibration:
    """The phase-error table and the projector's gamma from sets of a flat board.

    Parameters
    ----------
    captures : sequence of (N, H, W) image sets of a flat board (any poses), in projection order
    spec : PatternSpec they were captured with
    reference_phases : None, or a sequence of (H, W) true phases (rad) of the captures; None
        fits each board's phase with :func:`plane_reference_phase`
    n_bins : bins of the table
    min_modulation : float, DN; pixels with a smaller ``B`` are not used
    degree : polynomial degree of the board fit

    Returns
    -------
    PhaseErrorCalibration
    """
    captures = list(captures)
    if not captures:
        raise DecodeError("captures: expected at least one set of board images, got none")
    if reference_phases is not None:
        reference_phases = list(reference_phases)
        if len(reference_phases) != len(captures):
            raise DecodeError(f"reference_phases: expected one per capture ({len(captures)}), got "
                              f"{len(reference_phases)}")
    phis, refs, valids = [], [], []
    for i, images in enumerate(captures):
        f = analyze_fringes(images, spec.shifts, min_modulation=min_modulation)
        if reference_phases is None:
            ref = plane_reference_phase(f.wrapped_phase, f.valid, degree=degree)
        else:
            ref = np.asarray(reference_phases[i], np.float64)
            if ref.shape != f.wrapped_phase.shape:
                raise DecodeError(f"reference_phases[{i}]: expected shape {f.wrapped_phase.shape}, got {ref.shape}")
        phis.append(f.wrapped_phase)
        refs.append(ref)
        valids.append(f.valid & np.isfinite(ref))
    phi, ref, valid = np.stack(phis), np.stack(refs), np.stack(valids)
    table = build_phase_error_table(phi, ref, valid, spec.shifts, n_bins=n_bins)
    before = _wrap(phi[valid].astype(np.float64) - ref[valid])
    after = _wrap(correct_phase(phi[valid], table).astype(np.float64) - ref[valid])
    gamma = fit_projector_gamma(np.asarray(captures[0]), refs[0], valids[0], spec)
    return PhaseErrorCalibration(table=table, gamma=gamma, rms_before=float(np.sqrt(np.mean(before ** 2))),
                                 rms_after=float(np.sqrt(np.mean(after ** 2))), n_pixels=int(valid.sum()))
