"""The public layer of the unwrapping: settings, result, validation, and the driver over the stages'
kernels (see :mod:`rig.decode.unwrap` for the method).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from rig.decode._workspace import Workspace
from rig.decode.errors import DecodeError
from rig.decode.unwrap._codes import _PHASE_CUT, N_BINS
from rig.decode.unwrap._core import _core_regions, _flatten, _rank_components
from rig.decode.unwrap._dilate import _dilate_cuts, _manhattan_dilate
from rig.decode.unwrap._edges import EdgeInputs, EdgeMaps, EdgeTests, _edges_kernel, _row_spans
from rig.decode.unwrap._finish import _erode_open_borders, _finalize, _resolve
from rig.decode.unwrap._grow import _drop_at_contacts, _grow

__all__ = ["UnwrapResult", "UnwrapSettings", "unwrap_phase", "infer_ordering"]


class UnwrapSettings(NamedTuple):
    """Thresholds of :func:`unwrap_phase`.

    Attributes
    ----------
    max_jump : float, rad; largest wrapped-phase step between neighbours that is crossed
    max_curvature : float, rad; pixels with a larger reliability measure ``D`` are not unwrapped
    ordering_min_step : float, rad; tolerance of the ordering test (a step against the order
        by more than this is unreliable)
    ordering_noise_dn : float, DN; with ``modulation`` given, the tolerance is at least 4 sigma
        of the step noise ``sqrt(2/3) noise / B`` of both pixels
    texture_step : float; relative change ``|A1 - A2| / max(A1, A2)`` that cuts an edge (with ``average``)
    texture_min_dn : float, DN; smallest step of ``A`` that cuts (noise in dark regions stays below it)
    texture_vertical_only : bool; apply the texture test to vertical edges only (where the ordering
        test can't help: a discontinuity along the rows, such as the jaw line), so that albedo
        features (eyes, lips) stay connected through their sides
    cut_margin : int, pixels; core pixels keep at least this Manhattan distance from cut pixels
    max_growth : int, pixels; the growth stage adds pixels at most this many steps from a core
    min_component : int, pixels; smaller components are dropped
    cut_drop_radius : int, pixels; pixels within this Manhattan distance of a cut pixel are left out
        (at a silhouette they see both surfaces); -1 keeps them all
    erode_open_borders : bool; leave out the pixels of a component next to a usable pixel that is
        not in it (where a region stops without a visible reason)
    texture_valleys : bool; (with the texture test) a pixel darker than both its neighbours above and
        below by together more than the texture step cuts its two vertical edges: a one-pixel dark
        line along the rows (a grazing or mixed pixel on an occluding contour such as a slanted jaw
        line) splits the shading step of the silhouette into two smaller steps that each pass the
        step test. Only along the columns, where the ordering test can't see a discontinuity:
        across the rows it does, and thin albedo lines there (lid, nostril folds) stay connected
    """

    max_jump: float = 2.0
    max_curvature: float = 1.2
    ordering_min_step: float = 0.1
    ordering_noise_dn: float = 2.0
    texture_step: float = 0.12
    texture_min_dn: float = 4.0
    texture_vertical_only: bool = False
    cut_margin: int = 3
    max_growth: int = 4
    min_component: int = 200
    cut_drop_radius: int = 2
    erode_open_borders: bool = True
    texture_valleys: bool = True


class UnwrapResult(NamedTuple):
    """Fringe orders and components of an unwrapped phase map.

    Attributes
    ----------
    fringe_order : (H, W) int32, the 2 pi multiple of each pixel, relative to its
        component; 0 where ``labels == 0``
    labels : (H, W) int32, component of each pixel, 1 for the largest, 2, ...;
        0 where not unwrapped
    component_sizes : (n_components + 1,) int64, pixels per label (index 0: 0)
    n_rejected : int, pixels rejected because their neighbours disagreed on their order or region
    n_dropped : int, pixels dropped: small components, and growth and contact pixels where
        two components touch
    """

    fringe_order: np.ndarray
    labels: np.ndarray
    component_sizes: np.ndarray
    n_rejected: int
    n_dropped: int

    def unwrapped_phase(self, wrapped_phase: np.ndarray) -> np.ndarray:
        """(H, W) float32, rad: ``wrapped + 2 pi * fringe_order``, NaN where not unwrapped."""
        out = np.asarray(wrapped_phase, np.float32) + np.float32(2 * np.pi) * self.fringe_order
        return np.where(self.labels > 0, out, np.float32(np.nan)).astype(np.float32)


class _Regions(NamedTuple):
    """The unwrapping on padded arrays. ``lab_pad`` holds the final component of each pixel
    (``comp_of`` is the identity and ``total_off`` zero then: the kernels that take provisional
    labels and their tables take these as well)."""

    lab_pad: np.ndarray  # (H+2, W+2) int32, component (<= 0: none)
    ord_pad: np.ndarray  # (H+2, W+2) int32, fringe order in the component's frame
    comp_of: np.ndarray  # (n_components + 1,) int32, identity
    total_off: np.ndarray  # (n_components + 1,) int32, zeros
    n_components: int
    n_rejected: int
    n_dropped: int
    row_lo: np.ndarray  # (H+2,) first usable column of each padded row
    row_hi: np.ndarray  # (H+2,) last usable column (< row_lo: none)
    sizes: np.ndarray  # (n_components + 1,) int64, pixels per component before the drops at cuts and borders


def _check_settings(settings: UnwrapSettings) -> None:
    if not (0 < settings.max_jump < np.pi):
        raise DecodeError(f"max_jump: expected a value in (0, pi) rad, got {settings.max_jump}")
    if not settings.max_curvature > 0:
        raise DecodeError(f"max_curvature: expected a positive value (rad), got {settings.max_curvature}")
    if settings.ordering_min_step < 0 or settings.ordering_noise_dn < 0:
        raise DecodeError(f"ordering_min_step, ordering_noise_dn: expected >= 0, got "
                          f"{settings.ordering_min_step}, {settings.ordering_noise_dn}")
    if not settings.texture_step > 0:
        raise DecodeError(f"texture_step: expected a positive relative step, got {settings.texture_step}")
    if settings.cut_drop_radius < -1:
        raise DecodeError(f"cut_drop_radius: expected >= -1 pixels, got {settings.cut_drop_radius}")
    if settings.cut_margin < 0 or settings.max_growth < 0:
        raise DecodeError(f"cut_margin, max_growth: expected >= 0 pixels, got "
                          f"{settings.cut_margin}, {settings.max_growth}")
    if settings.min_component < 1:
        raise DecodeError(f"min_component: expected at least 1 pixel, got {settings.min_component}")


def _unwrap_regions(ws: Workspace, avg_pad: np.ndarray | None, mod_pad: np.ndarray | None, ordering: int,
                    settings: UnwrapSettings, spans_ready: bool = False) -> _Regions:
    """Stages 1-3 on the workspace's padded phi_pad / valid_pad (1-pixel invalid border); the
    row spans of valid pixels are computed unless ``spans_ready`` (the fringe kernel gives them)."""
    phi_pad, valid_pad = ws.phi_pad, ws.valid_pad
    scale = N_BINS / settings.max_curvature
    qbin_pad, kr_pad, kd_pad, cut_pad = ws.qbin_pad, ws.kr_pad, ws.kd_pad, ws.cut_pad
    oc = 4.0 * math.sqrt(2.0 / 3.0) * settings.ordering_noise_dn
    lo, hi = ws.row_lo, ws.row_hi
    if not spans_ready:
        _row_spans(valid_pad, lo, hi)
    texture_code = 0 if avg_pad is None else (1 if settings.texture_vertical_only else 2)
    inputs = EdgeInputs(phi_pad, valid_pad, phi_pad if avg_pad is None else avg_pad,
                        phi_pad if mod_pad is None else mod_pad)
    tests = EdgeTests(texture_code, settings.texture_valleys, mod_pad is not None, int(ordering), oc,
                      settings.ordering_min_step, scale, settings.max_jump, settings.texture_step,
                      settings.texture_min_dn)
    maps = EdgeMaps(qbin_pad, kr_pad, kd_pad, cut_pad, ws.row_cut)
    i0, i1, j0, j1 = _edges_kernel(tuple(inputs), tuple(tests), tuple(maps), lo, hi)  # (plain tuples: see EdgeInputs)
    r = settings.cut_margin
    near_pad = cut_pad
    if r > 0:
        near_pad = ws.near_pad
        if i1 >= i0:  # only the box of the spans is read (and every cut pixel is in it)
            _manhattan_dilate(cut_pad[i0:i1 + 1, j0:j1 + 1], r, near_pad[i0:i1 + 1, j0:j1 + 1])
    lab_pad, ord_pad = ws.lab_pad, ws.ord_pad
    n_labels, n_rej, n_rest = _core_regions(qbin_pad, near_pad, kr_pad, kd_pad, lab_pad, ord_pad, ws.parent,
                                            ws.offs, ws.label_size, ws.rest, lo, hi)
    # labels n_labels + 1 + r: pixels grown from root r
    n_tab = n_labels + 1
    root_of, off_of, root_size = ws.root_of[:2 * n_tab], ws.off_of[:2 * n_tab], ws.root_size[:n_tab]
    _flatten(ws.parent, ws.offs, n_labels, ws.label_size, root_of, off_of, root_size)
    g_rej, m = _grow(qbin_pad, kr_pad, kd_pad, lab_pad, ord_pad, root_of, off_of, root_size, settings.max_growth,
                     ws.rest, n_rest, n_labels + 1, ws.c_p, ws.c_q, ws.depth, ws.queued, ws.nxt)
    # components by size; the small ones are dropped
    comp_of, sizes = ws.comp_of[:2 * n_tab], ws.sizes[:n_tab]
    n_comp, n_dropped = _rank_components(root_size, root_of, settings.min_component, comp_of, sizes)
    n_dropped = int(n_dropped)
    if m and n_comp > 1:
        n_dropped += _drop_at_contacts(lab_pad, n_labels, comp_of, ws.c_p, ws.c_q, m, r + 1, lo, hi)
    use_drop = settings.cut_drop_radius >= 0
    # the phase cuts (texture cuts sit on real surface), dilated by cut_drop_radius into near_pad
    # (drop_pad is not written then), else into drop_pad
    rd = max(settings.cut_drop_radius, 0)
    drop_pad = ws.near_pad if rd > 0 else ws.drop_pad
    _dilate_cuts(cut_pad, ws.row_cut, _PHASE_CUT, rd, drop_pad, i0 - rd, i1 + rd, j0 - rd, j1 + rd, True)
    n_dropped += _finalize(lab_pad, ord_pad, drop_pad, use_drop, comp_of, off_of, ws.comp_pad, lo, hi)
    if settings.erode_open_borders:
        n_dropped += _erode_open_borders(ws.comp_pad, qbin_pad, lo, hi, ws.grown_pad)
    n_comp = int(n_comp)
    return _Regions(ws.comp_pad, ord_pad, np.arange(n_comp + 1, dtype=np.int32), np.zeros(n_comp + 1, np.int32),
                    n_comp, int(n_rej + g_rej), n_dropped, lo, hi, sizes[:n_comp + 1].copy())


def infer_ordering(wrapped_phase: np.ndarray, valid: np.ndarray) -> int:
    """+1 or -1 when the wrapped phase clearly increases or decreases along image rows, else 0.

    On any surface seen by both devices of a rig with a horizontal baseline and
    vertical fringes, the projector column is monotonic along the camera's rows
    (the epipolar lines); 0 when fewer than 97% of the clear steps agree.
    """
    phi = np.asarray(wrapped_phase, np.float32)
    valid = np.asarray(valid, bool)
    ok = valid[:, 1:] & valid[:, :-1]
    d = phi[:, 1:] - phi[:, :-1]
    d = np.where(d > np.pi, d - 2 * np.pi, np.where(d < -np.pi, d + 2 * np.pi, d))[ok]
    d = d[np.abs(d) > 0.05]
    if d.size < 100:
        return 0
    pos = float(np.mean(d > 0))
    if pos >= 0.97:
        return 1
    if pos <= 0.03:
        return -1
    return 0


def unwrap_phase(wrapped_phase, valid=None, *, average=None, modulation=None, ordering="auto",
                 settings: UnwrapSettings = UnwrapSettings()) -> UnwrapResult:
    """Unwrap a wrapped phase map (see :mod:`rig.decode.unwrap` for the method).

    Parameters
    ----------
    wrapped_phase : (H, W) float, rad
    valid : (H, W) bool or None; pixels that may be unwrapped (default: the finite ones)
    average : (H, W) float or None, DN; the average intensity ``A``. With it, steps of the
        shading (``settings.texture_step``) also cut: safer at silhouettes, but it cuts at
        albedo edges too.
    modulation : (H, W) float or None, DN; the modulation ``B``, for a noise-adaptive
        tolerance of the ordering test
    ordering : +1, -1, 0, None or "auto"; the sign of the wrapped phase's steps along image
        rows on every surface both devices see (vertical fringes, horizontal baseline);
        0 or None: no ordering test; "auto": :func:`infer_ordering`.
    settings : UnwrapSettings

    Returns
    -------
    UnwrapResult; the unwrapped phase is ``result.unwrapped_phase(wrapped_phase)``.
    """
    phi = np.asarray(wrapped_phase)
    if phi.ndim != 2 or phi.dtype.kind != "f":
        raise DecodeError(f"wrapped_phase: expected an (H, W) float array, got {phi.dtype} of shape {phi.shape}")
    h, w = phi.shape
    finite = np.isfinite(phi)
    if valid is None:
        valid = finite
    else:
        valid = np.asarray(valid)
        if valid.shape != phi.shape:
            raise DecodeError(f"valid: expected shape {phi.shape} like wrapped_phase, got {valid.shape}")
        valid = valid.astype(bool) & finite
    _check_settings(settings)

    def padded(name, arr, dtype):
        if arr is None:
            return None
        arr = np.asarray(arr, dtype)
        if arr.shape != phi.shape:
            raise DecodeError(f"{name}: expected shape {phi.shape} like wrapped_phase, got {arr.shape}")
        out = np.zeros((h + 2, w + 2), dtype)
        out[1:-1, 1:-1] = np.where(np.isfinite(arr), arr, 0) if dtype == np.float32 else arr
        return out

    ws = Workspace(h, w)
    ws.phi_pad[1:-1, 1:-1] = np.where(finite, phi, 0.0)
    ws.valid_pad[1:-1, 1:-1] = valid
    avg_pad = padded("average", average, np.float32)
    mod_pad = padded("modulation", modulation, np.float32)
    if ordering is None:
        ordering = 0
    elif isinstance(ordering, str):
        if ordering != "auto":
            raise DecodeError(f"ordering: expected +1, -1, 0, None or 'auto', got {ordering!r}")
        ordering = infer_ordering(phi, valid)
    elif ordering not in (-1, 0, 1):
        raise DecodeError(f"ordering: expected +1, -1, 0, None or 'auto', got {ordering!r}")
    reg = _unwrap_regions(ws, avg_pad, mod_pad, int(ordering), settings)
    order = np.zeros((h, w), np.int32)
    comp = np.zeros((h, w), np.int32)
    sizes = np.zeros(reg.n_components + 1, np.int64)
    _resolve(reg.lab_pad, reg.ord_pad, order, comp, sizes)
    return UnwrapResult(fringe_order=order, labels=comp, component_sizes=sizes, n_rejected=reg.n_rejected,
                        n_dropped=reg.n_dropped)
