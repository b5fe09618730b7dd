"""The cubic B-spline FFD and the local registration."""

import numpy as np

from rig.sim.subject import sample_scan
from tracker.model import generic_face
from tracker.registration import control_lattice, lattice_weights, local_registration, prepare_scan
from tracker.registration.ffd import evaluate_ffd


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


def _dense_membrane_steps(theta, num, den, reg, n_steps):
    """Jacobi steps of the data + membrane terms on the whole lattice (edge-replicated neighbours)."""
    for _ in range(n_steps):
        p = np.pad(theta, ((1, 1), (1, 1), (1, 1), (0, 0)), mode="edge")
        mean = (p[2:, 1:-1, 1:-1] + p[:-2, 1:-1, 1:-1] + p[1:-1, 2:, 1:-1] + p[1:-1, :-2, 1:-1]
                + p[1:-1, 1:-1, 2:] + p[1:-1, 1:-1, :-2]) / 6.0
        d = den[..., None]
        theta = (d * (theta + num / (d + reg)) + reg * mean) / (d + reg)
    return theta


def test_the_compact_lattice_gives_the_whole_lattice_s_membrane_steps_on_the_supports():
    from tracker.registration._ffd_kernels import _membrane_step
    from tracker.registration.ffd import _compact_lattice

    rng = np.random.default_rng(6)
    # points on a curved sheet (a face-like surface) inside a much larger lattice box
    u, v = rng.uniform(-60, 60, (2, 3000))
    pts = np.stack([u, v, 0.004 * (u ** 2 + v ** 2)], axis=1)
    lat = control_lattice(pts.min(0) - [0, 0, 30], pts.max(0) + [0, 0, 30], 5.0)
    w = lattice_weights(pts, lat)
    for n_steps in (1, 2, 3, 4):
        compact = _compact_lattice(w.base, lat.shape, max(0, n_steps - 2))
        support = compact.index >= 0
        assert support.sum() < 0.6 * support.size  # the point of it
        # data only on the supports, as the samples give it
        den = np.where(support, rng.uniform(0.0, 2.0, lat.shape), 0.0)
        num = np.where(support[..., None], rng.normal(size=lat.shape + (3,)), 0.0)
        reg = 0.3
        dense = _dense_membrane_steps(np.zeros(lat.shape + (3,)), num, den, reg, n_steps)
        theta = np.zeros((compact.n, 3))
        order = compact.index[support]
        num_c, den_c = np.empty((compact.n, 3)), np.empty(compact.n)
        num_c[order], den_c[order] = num[support], den[support]
        for _ in range(n_steps):
            rhs, new = np.empty_like(theta), np.empty_like(theta)
            _membrane_step(theta, num_c, den_c, compact.neighbours, reg, rhs, new)
            theta = new
        # every point's support: its 4 x 4 x 4 control points
        reached = np.zeros(lat.shape, dtype=bool)
        for a in range(4):
            for b in range(4):
                for c in range(4):
                    reached[w.base[:, 0] + a, w.base[:, 1] + b, w.base[:, 2] + c] = True
        assert np.allclose(theta[compact.index[reached]], dense[reached], rtol=0, atol=1e-12), n_steps
        # consecutive numbers along z within a support (the kernels index 4 of them from the first)
        first = compact.index[w.base[:, 0], w.base[:, 1], w.base[:, 2]]
        assert np.array_equal(compact.index[w.base[:, 0], w.base[:, 1], w.base[:, 2] + 3], first + 3)
