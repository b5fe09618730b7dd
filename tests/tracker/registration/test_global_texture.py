"""The global stage's photometric term: its sites and what it refuses."""

import numpy as np
import pytest

from rig.sim.subject import make_sequence
from tracker.registration import Tracker, fit_global, prepare_scan
from tracker.registration.texture import TextureTerm, texture_pyramid


@pytest.fixture(scope="module")
def scene():
    seq = make_sequence("smile", 2, rng=4)
    tracker = Tracker()
    scan0 = seq.scan(0)
    first = tracker.initialize(scan0.xyz, seq.landmarks(0), scan0.texture)
    scan1 = seq.scan(1)
    surface = prepare_scan(scan1.xyz, scan1.texture, stride=2)
    cfg = tracker.config
    pyramid = texture_pyramid(scan1.texture, cfg.texture_sigmas_px, cfg.texture_shading_px,
                              valid=np.isfinite(scan1.xyz[..., 2]))
    return tracker, first, surface, pyramid


def _fit(tracker, first, surface, texture):
    nc = tracker.template.n_coarse
    return fit_global(tracker.model, surface, first.parameters, first.rotation, first.translation,
                      tracker.template.subdivision[:nc].tocsr(), tracker.model.detail[:nc], rigid=False,
                      site_correction=True, texture=texture)


def test_the_texture_must_sit_on_the_sites(scene):
    tracker, first, surface, pyramid = scene
    nc = tracker.template.n_coarse
    carried = tracker._carried[:, :nc]
    with pytest.raises(ValueError, match="texture: expected the sites"):
        _fit(tracker, first, surface, TextureTerm(pyramid=pyramid, index=np.arange(1, nc + 1), carried=carried))
    with pytest.raises(ValueError, match="texture: expected the sites"):
        _fit(tracker, first, surface, TextureTerm(pyramid=pyramid, index=np.arange(nc - 1), carried=carried[:, :-1]))


def test_a_texture_without_any_sample_leaves_the_geometric_fit_as_it_is(scene):
    # no site carries a first-frame texture (NaN): the term adds nothing
    tracker, first, surface, pyramid = scene
    nc = tracker.template.n_coarse
    none = TextureTerm(pyramid=pyramid, index=np.arange(nc), carried=np.full((pyramid.n_levels, nc), np.nan))
    a = _fit(tracker, first, surface, None)
    b = _fit(tracker, first, surface, none)
    np.testing.assert_array_equal(a.parameters, b.parameters)
    carried = TextureTerm(pyramid=pyramid, index=np.arange(nc), carried=tracker._carried[:, :nc])
    c = _fit(tracker, first, surface, carried)
    assert not np.allclose(a.parameters, c.parameters)


def test_the_jacobian_rows_are_each_direction_times_the_rotated_site_jacobian():
    from tracker.registration.global_fit import _jacobian_rows
    from tracker.registration.rigid import rotation_from_vector

    rng = np.random.default_rng(21)
    k_sites, n_p = 300, 17
    d, x = rng.normal(size=(k_sites, 3)), rng.normal(0.0, 50.0, (k_sites, 3))
    js = rng.normal(size=(k_sites, 3, n_p))
    r = rotation_from_vector(np.array([0.1, -0.2, 0.05]))
    centroid = x.mean(axis=0)
    rows = _jacobian_rows(d, r, js, x, centroid)
    # row k: d_k . dx_k/d(omega, tau, q), x_k = R s_k(q) + t rotated about the centroid
    expected = np.stack([np.concatenate([np.cross(x[k] - centroid, d[k]), d[k], d[k] @ (r @ js[k])])
                         for k in range(k_sites)])
    assert np.allclose(rows, expected, rtol=0.0, atol=1e-12)
    assert np.allclose(_jacobian_rows(d, r, js, x, None), expected[:, 6:], rtol=0.0, atol=1e-12)
