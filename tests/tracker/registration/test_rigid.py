"""Umeyama and robust point-to-plane ICP recover known motions."""

import numpy as np
import pytest

from rig.sim.subject import sample_scan
from tracker.model import generic_face
from tracker.registration import prepare_scan, rigid_icp, rotation_from_vector, umeyama


def _placed_face():
    tpl = generic_face()
    v = tpl.fine_vertices + np.array([0.0, 0.0, 800.0])
    return v, tpl.fine_faces


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(30, 3)) * 40
    r = rotation_from_vector([0.1, -0.3, 0.2])
    dst = 1.1 * src @ r.T + [5.0, -3.0, 800.0]
    sim = umeyama(src, dst)
    assert np.allclose(sim.rotation, r, atol=1e-9)
    assert sim.scale == pytest.approx(1.1, abs=1e-9)
    assert np.allclose(sim.translation, [5.0, -3.0, 800.0], atol=1e-7)


def test_umeyama_rejects_collinear_points():
    src = np.stack([np.arange(5.0), np.zeros(5), np.zeros(5)], axis=1)
    with pytest.raises(ValueError, match="collinear"):
        umeyama(src, src)


def test_icp_recovers_a_known_rigid_motion_despite_outliers_and_holes():
    rng = np.random.default_rng(3)
    v, f = _placed_face()
    # hair: a rough blob in front of the forehead that is not on the model
    scan = sample_scan(v, f, rng=rng, n_holes=3).xyz.astype(np.float64)
    hair = np.isfinite(scan[..., 2]) & (np.arange(scan.shape[0])[:, None] < 110)
    scan[hair, 2] -= 6.0 + rng.uniform(0, 4, hair.sum())
    surface = prepare_scan(scan)
    r_true = rotation_from_vector(np.deg2rad([3.0, -4.0, 2.0]))
    centre = v.mean(0)
    t_true = centre - r_true @ centre + np.array([4.0, -3.0, 5.0])
    # model points are the face moved by the inverse motion: ICP must find (r_true, t_true)
    model_pts = (v[::4] - t_true) @ r_true
    res = rigid_icp(surface, model_pts, max_iter=40, max_distance=15.0, trim=0.8)
    angle = np.degrees(np.arccos(np.clip((np.trace(res.rotation.T @ r_true) - 1) / 2, -1, 1)))
    assert angle < 0.05
    assert np.linalg.norm(res.translation - t_true) < 0.1
    assert res.converged
    assert res.rms < 0.3


def test_the_trimming_quantile_is_numpy_s_linear_quantile_of_the_valid_pairs():
    from tracker.registration.rigid import _trim_cut

    rng = np.random.default_rng(8)
    for n in (1, 2, 3, 10, 1047):
        values = rng.normal(size=n + 5)
        valid = np.ones(n + 5, dtype=bool)
        valid[rng.choice(n + 5, 5, replace=False)] = False
        for q in (0.0, 0.5, 0.85, 0.999, 1.0):
            expected = float(np.quantile(np.abs(values[valid]), q))
            assert _trim_cut(values, valid, n, q) == pytest.approx(expected, rel=1e-12, abs=0)


def test_the_icp_step_s_system_is_the_weighted_point_to_plane_least_squares_problem():
    from tracker.registration.rigid import _point_to_plane_system

    rng = np.random.default_rng(9)
    n = 400
    x = rng.normal(size=(n, 3)) * 30 + [0.0, 0.0, 800.0]
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    res = rng.standard_t(2, size=n)  # heavy tails: the trim and the Huber loss both act
    valid = rng.uniform(size=n) > 0.1
    prior = rng.uniform(0.2, 1.0, size=n)
    n_valid, h, g, centroid, rms, n_inliers = _point_to_plane_system(x, nrm, res, valid, prior, 0.8, 1.0)
    # the definition, written out
    keep = valid & (np.abs(res) <= np.quantile(np.abs(res[valid]), 0.8))
    w = prior * np.where(np.abs(res) <= 1.0, 1.0, 1.0 / np.abs(res)) * keep
    c = (w[:, None] * x).sum(0) / w.sum()
    a = np.concatenate([np.cross(x - c, nrm), nrm], axis=1)
    assert n_valid == valid.sum() and n_inliers == keep.sum()
    assert np.allclose(centroid, c, rtol=0, atol=1e-9)
    assert np.allclose(h, (a * w[:, None]).T @ a + 1e-9 * np.eye(6), rtol=1e-12, atol=1e-9)
    assert np.allclose(g, (a * w[:, None]).T @ res, rtol=1e-12, atol=1e-9)
    assert rms == pytest.approx(np.sqrt((w * res ** 2).sum() / w.sum()), rel=1e-12)


def test_pairs_that_all_have_zero_prior_weight_pull_nothing():
    from tracker.registration.rigid import _point_to_plane_system

    rng = np.random.default_rng(10)
    x = rng.normal(size=(50, 3)) + [0.0, 0.0, 800.0]
    nrm = np.tile([0.0, 0.0, -1.0], (50, 1))
    res = rng.normal(size=50)
    n_valid, h, g, _, rms, n_inliers = _point_to_plane_system(x, nrm, res, np.ones(50, bool), np.zeros(50), 0.9, 1.0)
    assert n_valid == 50 and n_inliers == 45
    assert np.array_equal(g, np.zeros(6)) and np.array_equal(h, 1e-9 * np.eye(6))
    assert rms == np.inf
