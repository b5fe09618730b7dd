"""The local stage's row bookkeeping: orderings and gathers that must equal their NumPy definitions exactly."""

import numpy as np
import pytest

from tracker.registration._ffd_kernels import _add_rows, _largest_move, _rows_sum, _set_pulls, _set_rows_difference
from tracker.registration.ffd import _cell_key, _image_order, _lattice_order, _lattice_rows, control_lattice, lattice_weights


@pytest.mark.parametrize("n", [0, 1, 7, 5000])
def test_the_lattice_order_is_numpy_s_stable_argsort_of_the_cell_keys(n):
    rng = np.random.default_rng(n)
    shape = (13, 17, 9)
    base = np.stack([rng.integers(0, s - 3, n) for s in shape], axis=1)  # many ties
    assert np.array_equal(_lattice_order(base, shape), np.argsort(_cell_key(base, shape), kind="stable"))


@pytest.mark.parametrize("n", [0, 1, 9, 16000])
def test_the_image_order_is_numpy_s_lexsort_by_band_then_column(n):
    rng = np.random.default_rng(100 + n)
    band = np.floor(rng.uniform(-3, 60, n))
    col = np.round(rng.uniform(-5, 640, n), 1)  # ties within a band
    assert np.array_equal(_image_order(band, col), np.lexsort((col, band)))
    # bands that are not whole numbers (or too far apart) fall back to lexsort itself
    odd = band + 0.5 * (np.arange(n) % 2)
    assert np.array_equal(_image_order(odd, col), np.lexsort((col, odd)))
    far = band.copy()
    far[: n // 2] = 1e300
    assert np.array_equal(_image_order(far, col), np.lexsort((col, far)))


def test_lattice_rows_are_the_rows_sorted_by_cell_with_their_b_spline_weights():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-60.0, 60.0, (3000, 3)) + [0.0, 0.0, 800.0]
    rows = np.sort(rng.choice(3000, 1200, replace=False))
    lattice = control_lattice(pts.min(0) - 1.0, pts.max(0) + 1.0, 8.0)
    ref = lattice_weights(pts[rows], lattice)
    order = np.argsort(_cell_key(ref.base, lattice.shape), kind="stable")
    got_rows, got = _lattice_rows(pts, rows, lattice)
    assert np.array_equal(got_rows, rows[order])
    assert np.array_equal(got.base, ref.base[order])
    assert np.array_equal(got.weights, ref.weights[order])


def test_the_row_gathers_and_scatters_are_their_numpy_definitions():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    rows = rng.choice(50, 20, replace=False)
    vals = rng.normal(size=(20, 3))
    assert np.array_equal(_rows_sum(a, b, rows), a[rows] + b[rows])
    out = a.copy()
    _set_rows_difference(out, rows, vals, b)
    ref = a.copy()
    ref[rows] = vals - b[rows]
    assert np.array_equal(out, ref)
    out = a.copy()
    _add_rows(out, rows, vals)
    ref = a.copy()
    ref[rows] += vals
    assert np.array_equal(out, ref)
    # the data term's pulls: -phi n where the pair is valid, nothing elsewhere
    target, omega = np.full((50, 3), 7.0), np.full(50, 7.0)
    ok = rng.uniform(size=20) > 0.4
    phi, nrm = rng.normal(size=20), rng.normal(size=(20, 3))
    _set_pulls(target, omega, rows, ok, phi, nrm)
    assert np.array_equal(target[rows], np.where(ok[:, None], -phi[:, None] * nrm, 0.0))
    assert np.array_equal(omega[rows], ok.astype(float))
    rest = np.setdiff1d(np.arange(50), rows)
    assert np.all(target[rest] == 7.0) and np.all(omega[rest] == 7.0)
    x = a[rows] + rng.normal(0.0, 0.1, (20, 3))
    assert _largest_move(a, rows, x) == pytest.approx(np.sqrt(((a[rows] - x) ** 2).sum(1).max()), rel=1e-15)
    assert _largest_move(a, rows[:0], x[:0]) == 0.0
