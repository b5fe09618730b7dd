"""EdgeStretch: the per-vertex stretch of a mesh against its rest shape (the texture's stretch weights)."""

import numpy as np
import pytest

from tracker.model.mesh import unique_edges
from tracker.registration.rigid import rotation_from_vector
from tracker.registration.texture import EdgeStretch


def _grid(n=12, pitch=1.5):
    """A flat triangulated n x n grid (mm) and its faces."""
    gy, gx = np.mgrid[0:n, 0:n].astype(np.float64) * pitch
    vertices = np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], axis=1), np.stack([a, d, c], axis=1)])
    return vertices, faces


def test_a_rigid_motion_stretches_nothing():
    rest, faces = _grid()
    gauge = EdgeStretch.from_mesh(rest, faces)
    moved = rest @ rotation_from_vector(np.array([0.3, -0.2, 0.5])).T + np.array([10.0, -4.0, 800.0])
    np.testing.assert_allclose(gauge.rms_stretch(moved), 0.0, atol=1e-9)


def test_a_uniform_scaling_stretches_every_vertex_by_the_tanh_of_its_log():
    rest, faces = _grid()
    gauge = EdgeStretch.from_mesh(rest, faces)
    np.testing.assert_allclose(gauge.rms_stretch(2.0 * rest), 0.6, rtol=1e-9)  # (4 - 1) / (4 + 1)
    np.testing.assert_allclose(gauge.rms_stretch(0.5 * rest), 0.6, rtol=1e-9)  # halved: as much
    np.testing.assert_allclose(gauge.rms_stretch(1.01 * rest), np.tanh(np.log(1.01)), rtol=1e-9)
    assert np.tanh(np.log(1.01)) == pytest.approx(np.log(1.01), rel=1e-4)  # ~ log r for small stretches


def test_a_stretch_along_one_axis_is_the_rms_over_each_vertex_s_edges():
    rest, faces = _grid()
    gauge = EdgeStretch.from_mesh(rest, faces)
    stretched = rest * np.array([1.5, 1.0, 1.0])
    edges, _ = unique_edges(faces)
    d = rest[edges[:, 1]] - rest[edges[:, 0]]
    ratio = np.linalg.norm(d * [1.5, 1.0, 1.0], axis=1) / np.linalg.norm(d, axis=1)
    # by hand for one inner vertex: its edges' log ratios (x edges log 1.5, y edges 0, diagonals between)
    v = 5 * 12 + 5
    mine = np.flatnonzero((edges == v).any(axis=1))
    assert len(mine) == 6
    expected = np.sqrt(np.mean(np.tanh(np.log(ratio[mine])) ** 2))
    assert gauge.rms_stretch(stretched)[v] == pytest.approx(expected, rel=1e-12)
    assert 0.0 < expected < np.tanh(np.log(1.5))


def test_a_local_stretch_shows_only_where_it_is():
    rest, faces = _grid()
    gauge = EdgeStretch.from_mesh(rest, faces)
    moved = rest.copy()
    moved[rest[:, 0] > 8.0, 0] += 6.0  # a step: the edges across x = 8 mm get longer, nothing else
    s = gauge.rms_stretch(moved)
    across = (rest[:, 0] > 6.5) & (rest[:, 0] < 9.5)
    assert np.all(s[~across] < 1e-9)
    assert np.all(s[across] > 0.3)


def test_bad_input_is_refused_with_the_argument_named():
    rest, faces = _grid()
    with pytest.raises(ValueError, match="rest_vertices"):
        EdgeStretch.from_mesh(rest[:, :2], faces)
    with pytest.raises(ValueError, match="faces"):
        EdgeStretch.from_mesh(rest, faces + len(rest))
    dup = rest.copy()
    dup[1] = dup[0]
    with pytest.raises(ValueError, match="zero-length"):
        EdgeStretch.from_mesh(dup, faces)
    gauge = EdgeStretch.from_mesh(rest, faces)
    with pytest.raises(ValueError, match="vertices"):
        gauge.rms_stretch(rest[:-1])
