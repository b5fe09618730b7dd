"""The cubic B-spline FFD and the local registration."""

import numpy as np

from tracker.model import generic_face
from tracker.registration import control_lattice, lattice_weights, local_registration, prepare_scan
from tracker.registration.ffd import evaluate_ffd
from tracker.synthetic import sample_scan


def test_bspline_weights_are_a_partition_of_unity_and_reproduce_linear_fields():
    rng = np.random.default_rng(4)
    pts = rng.uniform(-50, 50, size=(500, 3))
    lat = control_lattice(pts.min(0), pts.max(0), 7.0)
    w = lattice_weights(pts, lat)
    total = np.einsum("na,nb,nc->n", w.weights[:, 0], w.weights[:, 1], w.weights[:, 2])
    assert np.allclose(total, 1.0)
    # control displacements sampled from a linear field reproduce it exactly (cubic B-splines)
    grid = np.stack(np.meshgrid(*[lat.origin[k] + lat.spacing * np.arange(lat.shape[k]) for k in range(3)],
                                indexing="ij"), axis=-1)
    a = np.array([[0.01, 0.02, -0.01], [0.0, 0.03, 0.01], [-0.02, 0.0, 0.01]])
    theta = grid @ a.T + [1.0, -2.0, 0.5]
    assert np.allclose(evaluate_ffd(w, theta), pts @ a.T + [1.0, -2.0, 0.5], atol=1e-9)


def test_local_registration_fits_a_smoothly_deformed_surface():
    rng = np.random.default_rng(5)
    tpl = generic_face()
    v = tpl.fine_vertices + np.array([0.0, 0.0, 800.0])
    # the scanned surface: the face with a smooth bulge of up to 3 mm
    bump = 3.0 * np.exp(-((v[:, 0] - 20) ** 2 + (v[:, 1] + 10) ** 2) / (2 * 25.0 ** 2))
    target = v + np.array([0.0, 0.0, -1.0]) * bump[:, None]
    surface = prepare_scan(sample_scan(target, tpl.fine_faces, rng=rng, depth_noise_mm=0.0, n_holes=0).xyz)
    res = local_registration(surface, v, spacings=(16.0, 8.0, 4.0), iterations=(3, 3, 3), band=(6.0, 4.0, 2.0))
    from tracker.evaluate import closest_points_on_mesh

    inner = np.flatnonzero((np.abs(v[:, 0]) < 50) & (np.abs(v[:, 1]) < 70))[::10]
    _, d_before = closest_points_on_mesh(target, tpl.fine_faces, v[inner])
    _, d_after = closest_points_on_mesh(target, tpl.fine_faces, res.vertices[inner])
    assert np.sqrt(np.mean(d_before ** 2)) > 0.5  # the bump is there to fit
    assert np.sqrt(np.mean(d_after ** 2)) < 0.05
