"""Texture constancy: the photometric residual at the vertices, and vertices whose texture stopped matching."""

import numpy as np
import pytest

from tests.tracker.registration.test_texture import CX, CY, F, Z, _plane, _skin
from tracker.registration import prepare_scan
from tracker.registration.ffd import local_registration, texture_residual
from tracker.registration.texture import TextureTerm, sample_texture, texture_pyramid, vertex_pixels

SIGMAS = (4.0, 2.0, 1.0)


def _material():
    """Points on the plane z = 800 mm, every 3 pixels over the middle of the image."""
    gy, gx = np.mgrid[150:330:3, 220:420:3].astype(np.float64)
    return np.stack([(gx.ravel() - CX) / F * Z, (gy.ravel() - CY) / F * Z, np.full(gx.size, Z)], axis=1)


def _carried(surface, pyramid, points):
    vp = vertex_pixels(surface, points)
    return np.stack([sample_texture(pyramid, k, vp.pixels).value for k in range(len(SIGMAS))])


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(5)
    surface = prepare_scan(_plane().astype(np.float32), stride=2)
    first = _skin(rng)
    # the next frame: the same skin, except a 40 x 40 pixel patch whose texture changed (not a motion)
    changed = first.copy()
    changed[200:240, 300:340] = _skin(rng)[200:240, 300:340]
    material = _material()
    carried = _carried(surface, texture_pyramid(first, SIGMAS, 5.0), material)
    u = material[:, 0] / Z * F + CX
    v = material[:, 1] / Z * F + CY
    # the patch's inside, away from its border by more than the pyramid's reach
    inside = (u > 312) & (u < 328) & (v > 212) & (v < 228)
    outside = (np.abs(u - 320) > 40) | (np.abs(v - 220) > 40)
    return surface, texture_pyramid(changed, SIGMAS, 5.0), material, carried, inside, outside


def test_the_residual_is_zero_where_the_texture_kept_and_large_where_it_changed(scene):
    surface, pyramid, material, carried, inside, outside = scene
    term = TextureTerm(pyramid=pyramid, index=np.arange(len(material)), carried=carried)
    res = texture_residual(term, surface, material)
    assert res.valid[inside].all() and res.valid[outside].all()
    assert np.abs(res.residual[outside]).max() < 1e-5  # same positions, same texture
    assert np.sqrt(np.mean(res.residual[inside] ** 2)) > 0.05  # skin of 10% contrast, another pattern
    # and a slide of 1.5 mm along the plane shows as a residual where the texture kept
    moved = texture_residual(term, surface, material + [1.5, 0.0, 0.0])
    assert np.sqrt(np.mean(moved.residual[outside] ** 2)) > 0.03


def test_an_unreliable_vertex_weighs_nothing(scene):
    # reliability 0 on the changed patch gives the same fit as a term without those vertices' texture
    surface, pyramid, material, carried, inside, outside = scene
    start = material + [1.0, -0.5, 0.0]
    changed = ~outside
    reliability = np.where(changed, 0.0, 1.0)
    kwargs = dict(spacings=(16.0, 8.0, 4.0), iterations=(3, 3, 3), band=(3.0, 3.0, 2.0))
    gated = local_registration(surface, start, texture=TextureTerm(
        pyramid=pyramid, index=np.arange(len(start)), carried=carried, reliability=reliability), **kwargs)
    without = local_registration(surface, start, texture=TextureTerm(
        pyramid=pyramid, index=np.arange(len(start)), carried=np.where(changed, np.nan, carried)), **kwargs)
    np.testing.assert_allclose(gated.vertices, without.vertices, atol=1e-9)
    # and the rest of the skin still brings the slide back
    err = np.linalg.norm(gated.vertices - material, axis=1)
    assert np.median(err[outside]) < 0.15


def test_a_reliability_of_another_length_is_refused(scene):
    surface, pyramid, material, carried, _, _ = scene
    term = TextureTerm(pyramid=pyramid, index=np.arange(len(material)), carried=carried,
                       reliability=np.ones(len(material) - 1))
    with pytest.raises(ValueError, match="reliability"):
        local_registration(surface, material, spacings=(8.0,), iterations=(1,), band=(2.0,), texture=term)


def test_texture_residual_checks_its_vertices(scene):
    surface, pyramid, material, carried, _, _ = scene
    term = TextureTerm(pyramid=pyramid, index=np.arange(len(material)), carried=carried)
    with pytest.raises(ValueError, match="vertices"):
        texture_residual(term, surface, material[:, :2])
    with pytest.raises(ValueError, match="term"):
        texture_residual(term, surface, material[:10])


def test_the_residual_of_each_vertex_is_its_own_whatever_the_order_of_the_others(scene):
    # texture_residual samples in image order for the caches: shuffling the vertices shuffles the answers
    from tracker.registration.texture import texture_forces

    surface, pyramid, material, carried, inside, outside = scene
    rng = np.random.default_rng(8)
    points = material + rng.normal(0.0, 0.3, material.shape)
    term = TextureTerm(pyramid=pyramid, index=np.arange(len(points)), carried=carried)
    res = texture_residual(term, surface, points)
    lev = len(SIGMAS) - 1
    _, minus_r, _, ok = texture_forces(term, surface, points, lev, carried[lev])
    assert ok.mean() > 0.8
    assert np.array_equal(res.valid, ok)
    assert np.array_equal(res.residual, np.where(ok, -minus_r, 0.0))
    shuffle = rng.permutation(len(points))
    shuffled = texture_residual(TextureTerm(pyramid=pyramid, index=np.arange(len(points)),
                                            carried=carried[:, shuffle]), surface, points[shuffle])
    assert np.array_equal(shuffled.residual, res.residual[shuffle])
    assert np.array_equal(shuffled.valid, res.valid[shuffle])


def test_the_tracker_updates_the_constancy_of_the_vertices_it_samples_the_texture_of_and_keeps_the_others(scene):
    from tracker.registration import Tracker

    surface, pyramid, material, carried, inside, outside = scene
    tracker = Tracker()
    n = len(material) // 3
    tracker._n_textured = n  # as if only the first n vertices had texture samples in any stage
    term = TextureTerm(pyramid=pyramid, index=np.arange(len(material)), carried=carried)
    before = np.random.default_rng(9).uniform(0.0, 0.01, len(material))
    points = material + [0.4, 0.0, 0.0]
    got = tracker._texture_constancy(term, surface, points, before)
    res = texture_residual(term, surface, points)
    a = tracker.config.texture_constancy_memory
    full = np.where(res.valid, a * before + (1.0 - a) * res.residual ** 2, before)
    assert res.valid[:n].mean() > 0.8
    assert np.array_equal(got[:n], full[:n])
    assert np.array_equal(got[n:], before[n:])
