"""The local stage's lattice kernels against their definitions on explicit (N, 64) tensor weights.

The kernels buffer a support's 64 control points while consecutive rows share it (rows in lattice
order); rows in any order must give the same sums.
"""

import numpy as np
import pytest

from tracker.registration._ffd_kernels import _accumulate_terms, _evaluate_compact
from tracker.registration.ffd import _cell_key, _compact_lattice, control_lattice, lattice_weights


def _support(weights, compact):
    """(N, 64) tensor weights and (N, 64) compact control numbers of each point's support (16 a + 4 b + c)."""
    w = weights.weights
    tensor = np.einsum("na,nb,nc->nabc", w[:, 0], w[:, 1], w[:, 2]).reshape(-1, 64)
    a, b, c = np.meshgrid(np.arange(4), np.arange(4), np.arange(4), indexing="ij")
    cells = weights.base[:, None, :] + np.stack([a.ravel(), b.ravel(), c.ravel()], axis=1)[None]
    return tensor, compact.index[cells[..., 0], cells[..., 1], cells[..., 2]]


def _sheet(rng, n, spacing):
    """Points on a curved sheet, their lattice weights and compact lattice."""
    u, v = rng.uniform(-60, 60, (2, n))
    pts = np.stack([u, v, 0.004 * (u ** 2 + v ** 2)], axis=1)
    lat = control_lattice(pts.min(0) - 1.0, pts.max(0) + 1.0, spacing)
    w = lattice_weights(pts, lat)
    return lat, w, _compact_lattice(w.base, lat.shape, 1)


@pytest.mark.parametrize("in_lattice_order", [True, False])
def test_the_ffd_on_the_compact_lattice_is_the_sum_of_the_tensor_weights_times_the_control_points(in_lattice_order):
    rng = np.random.default_rng(11)
    lat, w, compact = _sheet(rng, 4000, 4.0)
    if in_lattice_order:  # as the local stage calls it: runs of rows sharing a support
        order = np.argsort(_cell_key(w.base, lat.shape), kind="stable")
        w = type(w)(base=np.ascontiguousarray(w.base[order]), weights=np.ascontiguousarray(w.weights[order]))
    theta = rng.normal(size=(compact.n, 3))
    tensor, number = _support(w, compact)
    start = rng.normal(size=(len(w.base), 3))
    out = start.copy()
    _evaluate_compact(w.base, w.weights, compact.index, theta, out)
    expected = start + np.einsum("nm,nmk->nk", tensor, theta[number])
    assert np.allclose(out, expected, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("in_lattice_order", [True, False])
def test_the_accumulated_terms_are_lee_wolberg_shin_sums_over_the_samples(in_lattice_order):
    rng = np.random.default_rng(12)
    lat, w, compact = _sheet(rng, 3000, 8.0)
    n = len(w.base)
    if in_lattice_order:
        order = np.argsort(_cell_key(w.base, lat.shape), kind="stable")
        w = type(w)(base=np.ascontiguousarray(w.base[order]), weights=np.ascontiguousarray(w.weights[order]))
    target = rng.normal(size=(n, 3))
    omega = np.where(rng.uniform(size=n) < 0.6, rng.uniform(0.5, 2.0, n), 0.0)  # data rows
    grad = rng.normal(size=(n, 3))
    rhs = rng.normal(size=n)
    gamma = np.where(rng.uniform(size=n) < 0.5, rng.uniform(0.1, 1.0, n), 0.0)  # texture rows, some both
    acc = np.zeros((compact.n, 13))
    _accumulate_terms(w.base, w.weights, compact.index, target, omega, grad, rhs, gamma, acc)
    tensor, number = _support(w, compact)
    s2 = (tensor ** 2).sum(axis=1)
    sq, cube = tensor ** 2, tensor ** 3 / s2[:, None]
    upper = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    per_sample = np.concatenate([
        cube[:, None] * (omega[:, None] * target)[..., None],
        (sq * omega[:, None])[:, None],
        cube[:, None] * (gamma * rhs)[:, None, None] * grad[..., None],
        sq[:, None] * np.stack([gamma * grad[:, i] * grad[:, j] for i, j in upper], axis=1)[..., None],
    ], axis=1)  # (N, 13, 64)
    expected = np.zeros((13, compact.n))
    for k in range(13):
        np.add.at(expected[k], number.ravel(), per_sample[:, k].ravel())
    assert np.allclose(acc, expected.T, rtol=1e-12, atol=1e-12)
