"""The response model: the ratio of ``B/A`` a footprint would measure with the cross and without it,
for a projector response ``p ** gamma``.
"""

from __future__ import annotations

import numpy as np

from rig.decode.marker._search import MarkerSearch


def modulation_ratio_model(levels: np.ndarray, pseudo_inverse: np.ndarray,
                           gamma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``B_E``, ``A_E`` and the measured phase of the projected light, for the response ``E = p ** gamma``.

    Parameters
    ----------
    levels : (N, S) float, pattern levels (fraction of full scale) of the N patterns at S true phases
    pseudo_inverse : (3, N) float, of the shift matrix (:func:`rig.decode.fringe.shift_pseudo_inverse`)
    gamma : float > 0

    Returns
    -------
    (B_E, A_E, phase): three (S,) float64: the N-step modulation and average of ``E``, and the
    wrapped phase (rad) the N-step formula gives. A pixel of albedo and shading ``c1`` and room
    light ``c0`` measures ``B / A = B_E / (c0 / c1 + A_E)``.
    """
    e = np.clip(np.asarray(levels, np.float64), 0.0, 1.0) ** float(gamma)
    a, c, s = np.asarray(pseudo_inverse, np.float64) @ e
    return np.hypot(c, s), a, np.arctan2(s, c)

def _binned_model(search: MarkerSearch, gamma: float, nb: int):
    """Per m (outside, inside): the fine samples' ``B_E``, ``A_E`` and the phase bin the decoder files
    them in (its measured phase, less the linear-contrast error when the decoder corrects the phase).
    Kept in ``search.models``: it depends only on the patterns, the gamma and the bins."""
    key = (float(gamma), int(nb))
    if key not in search.models:
        search.models[key] = _make_binned_model(search, gamma, nb)
    return search.models[key]

def _make_binned_model(search: MarkerSearch, gamma: float, nb: int):
    out = []
    be1, ae1, ph1 = modulation_ratio_model(search.levels_out, search.pseudo_inverse, gamma)
    true = -np.pi + (np.arange(ph1.size) + 0.5) * (2 * np.pi / ph1.size)
    error1 = np.angle(np.exp(1j * (ph1 - true)))  # the table the board would give, at measured phase ph1
    order = np.argsort(ph1)
    for levels in (search.levels_out, search.levels_in):
        be, ae, ph = modulation_ratio_model(levels, search.pseudo_inverse, gamma)
        if search.phase_corrected:
            ph = ph - np.interp(ph, ph1[order], error1[order], period=2 * np.pi)
        ph = np.angle(np.exp(1j * ph))
        b = np.clip(((ph + np.pi) * (nb / (2 * np.pi))).astype(np.int64), 0, nb - 1)
        out.append((be, ae, b, np.bincount(b, minlength=nb)))
    return out

def expected_marker_ratios(hist_in: np.ndarray, hist_out: np.ndarray, mean_out: float, gamma: float,
                           search: MarkerSearch) -> tuple[float, float]:
    """``(r0, rm)``: the ratio ``mean_in / mean_out`` of ``B/A`` a hypothesis's footprint would
    measure without the marker and with it, for the projector response ``p ** gamma``.

    ``hist_in`` / ``hist_out`` ((B,) float) count the footprint's pixels per bin of the phase the
    decoder measured (a gamma bends it, so the model is binned the same way: by the phase the
    N-step formula gives, less the table's error when ``search.phase_corrected``). The room light
    over the projector's light, ``a = c0 / c1``, is the one that makes the model's mean ``B/A``
    around the footprint equal the measured ``mean_out`` (``a = 0`` when even that is below it).
    For ``gamma = 1`` the ratios are 1 and ``contrast`` whatever ``a``.
    """
    (r0, rm), = expected_cross_ratios(np.asarray(hist_in, np.float64)[None], hist_out, mean_out, gamma, search)
    return float(r0), float(rm)

def expected_cross_ratios(hists_in: np.ndarray, hist_out: np.ndarray, mean_out: float, gamma: float,
                          search: MarkerSearch) -> np.ndarray:
    """:func:`expected_marker_ratios` of several footprints that share one surround (a cross and
    each of its arms): ``hists_in`` (K, B) -> (K, 2) ``(r0, rm)`` per footprint. The room light is
    solved once, from the surround.

    Each binned model is a per-bin mean over the fine samples, so its weighted sum over the bins
    is a weighted sum over the samples (:func:`_sample_weights`): no binning per evaluation.
    """
    hists_in = np.asarray(hists_in, np.float64)
    nb = hists_in.shape[1]
    (be1, ae1, b1, n1), (bem, aem, bm, nm) = _binned_model(search, gamma, nb)
    w_out = _sample_weights(np.asarray(hist_out, np.float64)[None], b1, n1)[0]
    a = _room_light(w_out, be1, ae1, float(mean_out)) if gamma != 1.0 else 0.0
    ref = w_out @ (be1 / (a + ae1))
    r0 = _sample_weights(hists_in, b1, n1) @ (be1 / (a + ae1))
    rm = _sample_weights(hists_in, bm, nm) @ (bem / (a + aem))
    return np.stack([r0, rm], axis=1) / ref

def _sample_weights(hists: np.ndarray, b: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(K, S) weights ``W`` with ``W @ q`` = the normalized histogram times the per-bin mean of ``q``
    over the samples in each bin (an empty bin takes the mean of all samples)."""
    w = hists / hists.sum(axis=1, keepdims=True)
    empty = w[:, n == 0].sum(axis=1, keepdims=True)
    return w[:, b] / n[b] + empty / b.size

#: the largest room light over projector light the model considers (a = c0 / c1)
_MAX_ROOM_LIGHT = 100.0

def _room_light(w_out: np.ndarray, be: np.ndarray, ae: np.ndarray, mean_out: float) -> float:
    """The room light ``a`` >= 0 at which the surround's model ``sum_s w_s be_s / (a + ae_s)``
    equals ``mean_out`` (0 when even ``a = 0`` gives less).

    The model is a convex decreasing function of ``a``: Newton's steps from ``a = 0`` rise to the
    root without overshooting it."""
    a = 0.0
    for _ in range(60):
        q = be / (a + ae)
        f = w_out @ q - mean_out
        if not f > 0:
            break
        step = f / (w_out @ (q / (a + ae)))  # -f / f'(a), f' = -sum w be / (a + ae)^2
        a = min(a + step, _MAX_ROOM_LIGHT)
        if step <= 1e-9 * (1.0 + a) or a == _MAX_ROOM_LIGHT:
            break
    return a

#: projector gammas tried by ``marker_search(..., projector_gamma="search")`` (1: linear, 3: the most
#: a projector is expected to bend its levels)
GAMMA_RANGE = (1.0, 1.4, 1.8, 2.2, 2.6, 3.0)
