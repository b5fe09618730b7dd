"""The renderer against geometry and radiometry worked out independently."""

import cv2
import numpy as np
import pytest

from rig.patterns import PatternSpec, fringe_patterns, marker_mask
from rig.sim.calibration import simulated_calibration
from rig.sim.render import Renderer, RenderSettings
from rig.sim.scenes import (
    MeshScene,
    face_scene,
    merge_meshes,
    plane_scene,
    rigid_transform,
    sphere_mesh,
    sphere_scene,
)

SPEC = PatternSpec(marker=None)


@pytest.fixture(scope="module")
def cal():
    return simulated_calibration()


@pytest.fixture(scope="module")
def renderer(cal):
    return Renderer(cal)


def _pixel_grid(w, h):
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([jj, ii], -1).reshape(-1, 2)


def _uniform(level, cal, n=1):
    w, h = cal.projector_size
    return np.full((n, h, w), level, dtype=np.uint8)


def _three_step(images, spec):
    """Least-squares fringe fit I_k = A + B cos(phi + delta_k): returns (A, B, phi) per pixel."""
    coef = np.linalg.lstsq(spec.shift_matrix(), images.reshape(len(images), -1).astype(np.float64), rcond=None)[0]
    shape = images.shape[1:]
    return coef[0].reshape(shape), np.hypot(coef[1], coef[2]).reshape(shape), np.arctan2(coef[2], coef[1]).reshape(shape)


def test_plane_points_are_the_ray_plane_intersections(cal, renderer):
    """xyz of each pixel = the pixel's distorted ray met with the plane, within 1e-3 mm."""
    sc = plane_scene(distance=780.0, tilt_deg=(12.0, -25.0))
    g = renderer.geometry(sc.mesh_at(0.0))
    assert g.seen.all()
    w, h = cal.camera_size
    pix = _pixel_grid(w, h)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    rays = cv2.undistortPoints(pix.reshape(-1, 1, 2), cal.camera_matrix, cal.camera_distortion,
                               None, None, None, crit).reshape(-1, 2)
    d = np.column_stack([rays, np.ones(len(rays))])
    t = (sc.plane_point @ sc.plane_normal) / (d @ sc.plane_normal)
    expected = d * t[:, None]
    np.testing.assert_allclose(g.xyz.reshape(-1, 3), expected, atol=1e-3, rtol=0)
    # and each point projects back onto its own pixel centre
    np.testing.assert_allclose(cal.project_to_camera(g.xyz.reshape(-1, 3)), pix, atol=1e-6, rtol=0)


def test_projector_coordinates_match_the_calibration(cal, renderer):
    sc = sphere_scene()
    g = renderer.geometry(sc.mesh_at(0.0))
    xyz = g.xyz[g.seen]
    np.testing.assert_allclose(g.projector_uv[g.seen], cal.project_to_projector(xyz), atol=1e-6, rtol=0)
    # the ground truth of a set agrees (float32)
    s = renderer.render_set(sc, fringe_patterns(SPEC), [0.0, 0.0, 0.0], rng=0)
    np.testing.assert_allclose(s.truth.projector_uv[s.truth.seen], cal.project_to_projector(
        s.truth.xyz[s.truth.seen].astype(np.float64)), atol=2e-3, rtol=0)
    assert np.isnan(s.truth.xyz[~s.truth.seen]).all() and not s.truth.lit[~s.truth.seen].any()


def test_sphere_silhouette_is_where_rays_miss_the_sphere(cal, renderer):
    sc = sphere_scene(radius=100.0, resolution_mm=1.0)
    g = renderer.geometry(sc.mesh_at(0.0))
    w, h = cal.camera_size
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    rays = cv2.undistortPoints(_pixel_grid(w, h).reshape(-1, 1, 2), cal.camera_matrix, cal.camera_distortion,
                               None, None, None, crit).reshape(-1, 2)
    d = np.column_stack([rays, np.ones(len(rays))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = np.array([0.0, 0.0, 800.0])
    miss = np.linalg.norm(np.cross(d, c), axis=1) - 100.0  # ray's distance from the centre minus R
    seen = g.seen.ravel()
    assert np.all(seen[miss < -0.1]) and not np.any(seen[miss > 0.0])
    # seen points lie on the sphere within the facets' error
    r = np.linalg.norm(g.xyz[g.seen] - c, axis=1)
    assert np.abs(r - 100.0).max() < 0.005


def test_an_occluder_casts_the_projector_shadow(cal, renderer):
    """A ball in front of a wall: wall points whose line to the projector crosses the ball are unlit."""
    wall = plane_scene(distance=950.0, size=(800.0, 700.0), cell_mm=10.0).mesh_at(0.0)
    ball_c, ball_r = np.array([0.0, 0.0, 650.0]), 40.0
    ball = sphere_mesh(ball_c, ball_r, resolution_mm=1.0)
    mesh = merge_meshes(wall, ball)
    g = renderer.geometry(mesh)
    settings = renderer.settings
    s = renderer.render_set(MeshScene(mesh), _uniform(255, cal, 3), [0, 0, 0], rng=0)

    on_wall = g.seen & (np.abs(g.xyz[..., 2] - 950.0) < 1e-6)
    p = g.xyz[on_wall]
    pc = cal.projector_center
    seg = p - pc
    t = np.clip(((ball_c - pc) @ seg.T) / np.einsum("ij,ij->i", seg, seg), 0, 1)
    dist = np.linalg.norm(pc + t[:, None] * seg - ball_c, axis=1)  # segment's closest approach to the centre
    lit = g.lit[on_wall]
    clear = dist > ball_r + 0.5
    blocked = dist < ball_r - 0.5
    assert blocked.sum() > 2000 and clear.sum() > 100_000
    assert lit[clear].all()
    assert not lit[blocked].any()
    # shadowed wall pixels get the room light only
    img = s.truth.images[0][on_wall]
    ambient = settings.ambient_dn * g.albedo[on_wall]
    np.testing.assert_allclose(img[blocked], ambient[blocked], rtol=1e-5)
    assert np.all(img[clear] > ambient[clear] + 50)
    # the ball itself is in front of the wall in the camera's view
    on_ball = g.seen & (np.linalg.norm(g.xyz - ball_c, axis=-1) < ball_r + 0.01)
    assert on_ball.sum() > 5000 and g.lit[on_ball].mean() > 0.8


def test_points_outside_the_projector_frame_get_no_projector_light(cal):
    k = cal.projector_matrix.copy()
    k[1, 1] *= 1.6  # a narrower projector: the camera's top and bottom rows see beyond its frame
    narrow = Renderer(cal.replace(projector_matrix=k))
    g = narrow.geometry(plane_scene().mesh_at(0.0))
    w, h = cal.projector_size
    u, v = g.projector_uv[..., 0], g.projector_uv[..., 1]
    inside = (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    assert 0.1 < (~inside).mean() < 0.9
    np.testing.assert_array_equal(g.lit, inside)
    img = narrow.radiance(g, narrow.emitted(_uniform(255, cal)))[0]
    np.testing.assert_allclose(img[~inside], narrow.settings.ambient_dn * g.albedo[~inside], rtol=1e-6)


def test_lambert_shading_and_inverse_square_falloff(cal, renderer):
    """Noiseless DN = k * albedo * (brightness * cos(i) * (d_ref / d)^2 + ambient), with i from the projector."""
    sc = plane_scene(distance=900.0, tilt_deg=(-15.0, 30.0), albedo=0.55)
    g = renderer.geometry(sc.mesh_at(0.0))
    img = renderer.radiance(g, renderer.emitted(_uniform(255, cal)), exposure_us=6000.0, gain=1.5)[0]
    st = renderer.settings
    to_proj = cal.projector_center - g.xyz
    d = np.linalg.norm(to_proj, axis=-1)
    cos_i = (to_proj @ sc.plane_normal) / d
    expected = 1.5 * 6000.0 / st.reference_exposure_us * 0.55 * (
        st.projector_brightness_dn * cos_i * (st.reference_distance_mm / d) ** 2 + st.ambient_dn)
    assert g.lit.mean() > 0.8
    np.testing.assert_allclose(img[g.lit], expected[g.lit], rtol=1e-5)


def test_projector_gamma_and_black_level(cal):
    st = RenderSettings(projector_gamma=2.2, projector_black_level=0.01, ambient_dn=0.0)
    r = Renderer(cal, st)
    g = r.geometry(plane_scene().mesh_at(0.0))
    lv = r.radiance(g, r.emitted(np.concatenate([_uniform(0, cal), _uniform(128, cal), _uniform(255, cal)])))
    ratio_mid = lv[1][g.lit] / lv[2][g.lit]
    ratio_black = lv[0][g.lit] / lv[2][g.lit]
    np.testing.assert_allclose(ratio_mid, 0.01 + 0.99 * (128 / 255) ** 2.2, rtol=1e-5)
    np.testing.assert_allclose(ratio_black, 0.01, rtol=1e-5)


def test_noiseless_phase_is_the_projector_column(cal, renderer):
    """Three-step phase of the noiseless images = 2 pi u / pitch of the true projector column (< 0.01 rad)."""
    for sc in (plane_scene(tilt_deg=(5.0, 25.0)), sphere_scene()):
        s = renderer.render_set(sc, fringe_patterns(SPEC), [0, 0, 0], rng=0)
        lit = s.truth.lit
        _, _, phi = _three_step(s.truth.images, SPEC)
        true = SPEC.absolute_phase(s.truth.projector_uv[..., 0].astype(np.float64))
        err = np.angle(np.exp(1j * (phi - true)))[lit]
        assert lit.sum() > 50_000
        assert np.abs(err).max() < 0.01


def test_marker_lowers_the_modulation_by_its_contrast(cal, renderer):
    spec = PatternSpec()
    s = renderer.render_set(plane_scene(), fringe_patterns(spec), [0, 0, 0], rng=0)
    a, b, _ = _three_step(s.truth.images, spec)
    uv = np.rint(s.truth.projector_uv).astype(int)
    inside_marker = marker_mask(spec)[uv[..., 1].clip(0, 1139), uv[..., 0].clip(0, 911)]
    # well inside the cross vs well outside it (2+ projector pixels from its edges)
    from scipy.ndimage import binary_dilation, binary_erosion

    core = binary_erosion(marker_mask(spec), iterations=2)[uv[..., 1].clip(0, 1139), uv[..., 0].clip(0, 911)]
    far = ~binary_dilation(marker_mask(spec), iterations=3)[uv[..., 1].clip(0, 1139), uv[..., 0].clip(0, 911)]
    ratio_in = np.median((b / a)[core])
    ratio_out = np.median((b / a)[far & (np.abs(s.truth.projector_uv[..., 0] - 456) < 60)])
    assert inside_marker.sum() > 100
    assert ratio_in / ratio_out == pytest.approx(spec.marker.contrast, rel=0.02)


def test_noise_matches_the_model_on_a_flat_patch(cal, renderer):
    """Measured std of (image - noiseless) = sqrt(read^2 + S / e + 1/12) within 3 %, unbiased."""
    for level, gain in ((128, 1.0), (150, 1.5)):
        s = renderer.render_set(plane_scene(), _uniform(level, cal, 4), [0, 0, 0, 0], gain=gain, rng=7)
        resid = s.images.astype(np.float64) - s.truth.images
        ok = (s.truth.images > 5) & (s.truth.images < 240)
        st = renderer.settings
        model = (gain * st.read_noise_dn) ** 2 + gain * s.truth.images / st.electrons_per_dn + 1 / 12
        np.testing.assert_allclose(s.truth.noise_std**2, model, rtol=1e-5)
        assert np.mean(resid[ok] ** 2) / np.mean(model[ok]) == pytest.approx(1.0, abs=0.03)
        assert abs(resid[ok].mean()) < 0.05


def test_saturation_and_quantization(cal, renderer):
    bright = Renderer(cal, RenderSettings(projector_brightness_dn=2000.0, read_noise_dn=0.0))
    s = bright.render_set(plane_scene(), _uniform(255, cal, 3), [0, 0, 0], rng=0)
    assert s.images.dtype == np.uint8
    assert (s.images[s.truth.images > 270] == 255).all()


def test_exposure_scales_the_signal(cal, renderer):
    g = renderer.geometry(sphere_scene().mesh_at(0.0))
    e = renderer.emitted(fringe_patterns(SPEC))
    np.testing.assert_allclose(renderer.radiance(g, e, exposure_us=2000.0),
                               renderer.radiance(g, e, exposure_us=4000.0) / 2, rtol=1e-6)


def test_defaults_give_a_face_below_saturation_with_strong_fringes(cal, renderer):
    s = renderer.render_set(face_scene(), fringe_patterns(SPEC), [0, 0, 0], rng=0)
    lit = s.truth.lit
    a, b, _ = _three_step(s.truth.images, SPEC)
    assert 195 < s.truth.images.max() < 250
    assert 55 < np.median(b[lit]) < 100
    assert 0.3 < lit.mean() < 0.5
    floor = np.sqrt(2 / 3) * s.truth.noise_std_rms[lit] / b[lit]
    assert 0.015 < np.median(floor) < 0.04


def test_each_exposure_sees_the_scene_at_its_own_time(cal, renderer):
    """A moving ball: image k is the ball rendered where it was at times[k]."""
    ball = sphere_mesh(radius=60.0, resolution_mm=2.0)
    speed = np.array([200.0, 0.0, 0.0])  # mm/s

    def pose(t):
        return rigid_transform(translation=speed * t)

    times = np.array([0.0, 0.01, 0.02])
    patterns = fringe_patterns(SPEC)
    moving = renderer.render_set(MeshScene(ball, pose=pose), patterns, times, rng=0)
    assert not moving.truth.static and moving.truth.reference_index == 1
    emitted = renderer.emitted(patterns)
    for k, t in enumerate(times):
        g = renderer.geometry(ball.transformed(pose(t)))
        np.testing.assert_array_equal(moving.truth.images[k], renderer.radiance(g, emitted[k:k + 1])[0])
    # the ground truth geometry is the middle exposure's: the ball moved 2 mm in x by then
    g0 = renderer.geometry(ball)
    c_seen = np.nanmean(moving.truth.xyz[moving.truth.seen], axis=0)
    c0 = np.nanmean(g0.xyz[g0.seen], axis=0)
    assert c_seen[0] - c0[0] == pytest.approx(2.0, abs=0.1)
    # the fringe images differ from a static capture where the ball moved
    static = renderer.render_set(MeshScene(ball.transformed(pose(0.01))), patterns, times, rng=0)
    assert static.truth.static
    np.testing.assert_array_equal(static.truth.images[1], moving.truth.images[1])
    assert np.abs(static.truth.images[0] - moving.truth.images[0]).max() > 50


def test_static_scenes_reuse_one_ray_casting(cal, renderer, monkeypatch):
    import rig.sim.render as render

    calls = []
    original = render._rasterize

    def counting(*args):
        calls.append(1)
        return original(*args)

    monkeypatch.setattr(render, "_rasterize", counting)
    r = Renderer(cal)
    r.render_set(plane_scene(), fringe_patterns(SPEC), [0.0, 0.01, 0.02], rng=0)
    assert len(calls) == 2  # one camera z-buffer and one shadow map for the three exposures


def test_bad_inputs_are_refused(cal, renderer):
    with pytest.raises(ValueError, match="patterns"):
        renderer.render_set(plane_scene(), np.zeros((3, 10, 10), np.uint8), [0, 0, 0])
    with pytest.raises(ValueError, match="times"):
        renderer.render_set(plane_scene(), fringe_patterns(SPEC), [0, 0])
    with pytest.raises(ValueError, match="exposure_us"):
        renderer.radiance(renderer.geometry(plane_scene().mesh_at(0)), renderer.emitted(_uniform(1, cal)),
                          exposure_us=-1.0)
    with pytest.raises(TypeError, match="mesh"):
        renderer.geometry("plane")


def _occluded_exactly(mesh, point, own_triangle, projector_center, bias=0.1):
    """Brute force: does the segment from ``point`` to the projector cross a triangle (not touching
    the point's own) more than ``bias`` from the point? (Moller-Trumbore over all triangles.)"""
    v, f = mesh.vertices, mesh.faces.astype(np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e1, e2 = b - a, c - a
    d = projector_center - point
    length = np.linalg.norm(d)
    d = d / length
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = point - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    w = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > bias) & (t < length)
    touching = np.isin(f, f[own_triangle]).any(axis=1)
    return bool((hit & ~touching).any())


def test_the_nose_shadow_agrees_with_exact_ray_casting(cal, renderer):
    """On a turned face, pixels in the nose's projector shadow and lit pixels along the shadow's
    edge are classified as brute-force ray casting says."""
    from scipy.ndimage import binary_dilation

    from rig.sim.scenes import head_pose

    sc = face_scene(pose=head_pose(yaw_deg=-20), resolution_mm=1.5)
    mesh = sc.mesh_at(0.0)
    g = renderer.geometry(mesh)
    facing = g.seen & g.in_frame
    to_proj = cal.projector_center - g.xyz
    cos_i = np.einsum("...k,...k->...", g.normal, to_proj) / np.linalg.norm(to_proj, axis=-1)
    shadow = facing & ~g.lit & (cos_i > 0.1)
    edge = binary_dilation(shadow, iterations=3) & g.lit
    assert shadow.sum() > 150 and edge.sum() > 300
    rng = np.random.default_rng(5)
    pc = cal.projector_center
    for mask, expected, min_agree in ((shadow, True, 0.98), (edge, False, 0.97)):
        idx = np.argwhere(mask)
        idx = idx[rng.choice(len(idx), 120, replace=False)]
        agree = [(_occluded_exactly(mesh, g.xyz[i, j], g.triangle[i, j], pc) == expected) for i, j in idx]
        assert np.mean(agree) >= min_agree
