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
    hist_in = np.asarray(hist_in, np.float64)
    hist_out = np.asarray(hist_out, np.float64)
    nb = hist_in.size
    (be1, ae1, b1, n1), (bem, aem, bm, nm) = _binned_model(search, gamma, nb)
    w_in = hist_in / hist_in.sum()
    w_out = hist_out / hist_out.sum()

    def binned(be, ae, b, n, a):
        q = be / (a + ae)
        total = np.bincount(b, weights=q, minlength=nb)
        return np.where(n > 0, total / np.maximum(n, 1), q.mean())  # an empty bin: the mean

    # the binned model without room light (a = 0) depends on the patterns, the gamma and the bins
    # only: kept in search.models with them
    key = ("no room light", float(gamma), int(nb))
    if key not in search.models:
        search.models[key] = (binned(be1, ae1, b1, n1, 0.0), binned(bem, aem, bm, nm, 0.0))
    dark1, darkm = search.models[key]

    def out_model(a: float) -> float:
        return float(w_out @ (dark1 if a == 0.0 else binned(be1, ae1, b1, n1, a)))

    a = 0.0
    # (a linear response gives the same ratios whatever the room light: no need to fit it)
    if gamma != 1.0 and out_model(0.0) > mean_out:
        lo, hi = 0.0, 100.0
        for _ in range(30):  # out_model decreases with a; 100 / 2**30 is far below what matters
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if out_model(mid) > mean_out else (lo, mid)
        a = 0.5 * (lo + hi)
    ref = out_model(a)
    if a == 0.0:
        return float(w_in @ dark1) / ref, float(w_in @ darkm) / ref
    return float(w_in @ binned(be1, ae1, b1, n1, a)) / ref, float(w_in @ binned(bem, aem, bm, nm, a)) / ref

#: projector gammas tried by ``marker_search(..., projector_gamma="search")`` (1: linear, 3: the most
#: a projector is expected to bend its levels)
GAMMA_RANGE = (1.0, 1.4, 1.8, 2.2, 2.6, 3.0)
