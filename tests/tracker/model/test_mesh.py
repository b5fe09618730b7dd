"""Loop subdivision as a sparse matrix: the fine mesh is a fixed combination of the coarse one."""

import numpy as np
import pytest

from tracker.model.generic import generic_coarse_mesh
from tracker.model.mesh import MeshError, loop_subdivision, subdivide

trimesh = pytest.importorskip("trimesh")


def test_subdivision_matrix_reproduces_an_independent_loop_subdivision():
    v, f = generic_coarse_mesh()
    expected, _ = trimesh.remesh.subdivide_loop(v, f, iterations=2)
    sub = subdivide(f, len(v), 2)
    fine = sub.matrix @ v
    assert fine.shape == expected.shape
    from scipy.spatial import cKDTree

    d, _ = cKDTree(expected).query(fine)
    assert d.max() < 1e-9


def test_subdivision_keeps_coarse_vertices_first_and_is_affine():
    rng = np.random.default_rng(0)
    v, f = generic_coarse_mesh()
    sub = subdivide(f, len(v), 2)
    assert np.allclose(np.asarray(sub.matrix.sum(axis=1)).ravel(), 1.0)
    # affine invariance: subdividing a moved mesh = moving the subdivided mesh
    a = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    t = rng.normal(size=3) * 50
    assert np.allclose(sub.matrix @ (v @ a.T + t), (sub.matrix @ v) @ a.T + t)
    # fine vertex i < N_coarse is the image of coarse vertex i: its row weighs vertex i most
    head = sub.matrix[: len(v)].toarray()
    assert np.array_equal(head.argmax(axis=1), np.arange(len(v)))
    assert sub.faces.shape == (16 * len(f), 3)


def test_subdivision_rejects_non_manifold_meshes():
    faces = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]])
    with pytest.raises(MeshError, match="manifold"):
        loop_subdivision(faces, 5)
