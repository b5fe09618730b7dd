"""The generic face model: meshes, landmarks, regions, parameters and their analytic Jacobians."""

import numpy as np
import pytest

from tracker.model import DEFAULT_PARAMETERS, build_face_model, generic_face
from tracker.model.deformation import mouth_line_distance


@pytest.fixture(scope="module")
def model():
    return build_face_model(generic_face())


def test_generic_face_has_the_two_resolutions_landmarks_and_regions():
    tpl = generic_face()
    assert 900 <= tpl.n_coarse <= 1200
    assert 14000 <= tpl.n_fine <= 18000
    assert set(tpl.landmarks) == set(range(1, 69))
    assert len(set(tpl.region_names)) >= 10
    fine = tpl.fine_vertices
    lm = {n: fine[i] for n, i in tpl.landmarks.items()}
    # a plausible face: the nose tip stands out most towards the camera (-z), eyes and mouth
    # corners left-right symmetric, eyes above the nose above the mouth above the chin (y down)
    assert lm[31][2] < fine[:, 2].min() + 1.0
    assert lm[37][0] < 0 < lm[46][0] and abs(lm[37][0] + lm[46][0]) < 2.0
    assert lm[49][0] < 0 < lm[55][0] and abs(lm[49][0] + lm[55][0]) < 2.0
    assert lm[40][1] < lm[31][1] < lm[52][1] < lm[58][1] < lm[9][1]
    inner = np.linalg.norm(lm[43] - lm[40])
    assert 25.0 < inner < 45.0  # inner eye corners ~34 mm apart


def test_parameters_are_a_small_intuitive_set(model):
    assert 17 <= model.n_parameters <= 25
    names = " ".join(model.names)
    for word in ("mouth_corner", "lip", "jaw", "cheek", "brow", "eyelid"):
        assert word in names
    assert np.all(model.weights.max(axis=1) > 0.3)


def test_jacobian_matches_finite_differences(model):
    rng = np.random.default_rng(1)
    q = rng.uniform(0.3, 0.7, model.n_parameters) * (model.upper - model.lower) + model.lower
    q = 0.4 * q
    ev = model.evaluate(q)
    for k in range(model.n_parameters):
        h = 1e-6 * max(1.0, abs(model.upper[k]))
        dq = np.zeros_like(q)
        dq[k] = h
        fd = (model.coarse(q + dq) - model.coarse(q - dq)) / (2 * h)
        assert np.allclose(ev.jacobian[:, :, k], fd, atol=1e-6 * max(1.0, np.abs(fd).max())), model.names[k]


def test_zero_parameters_give_the_rest_shape_and_the_fine_mesh_follows(model):
    q = np.zeros(model.n_parameters)
    assert np.array_equal(model.coarse(q), model.rest)
    q[model.names.index("jaw_open")] = 0.2
    tpl = model.template
    chin = tpl.landmarks[9]
    moved = model.fine(q)[chin] - model.fine_rest[chin]
    assert moved[1] > 5.0  # the chin goes down when the jaw opens
    forehead = tpl.landmarks[28]
    assert np.linalg.norm(model.fine(q)[forehead] - model.fine_rest[forehead]) < 1e-9


def test_the_jaw_glides_forward_as_it_opens(model):
    # a mandible opens by turning about its condyles while they glide forward: the glide moves the chin and
    # the lower lip towards the camera (the face frame's -z), the upper lip and the rest of the face not at all
    tpl = model.template
    q = np.zeros(model.n_parameters)
    q[model.names.index("jaw_protrude")] = 3.0
    moved = model.fine(q) - model.fine_rest
    forward = -model.frame[:, 2]
    for n in (9, 58):  # chin, lower lip
        d = moved[tpl.landmarks[n]]
        assert 1.5 < d @ forward <= 3.0 + 1e-9, n
        assert np.linalg.norm(d - (d @ forward) * forward) < 1e-6 * np.linalg.norm(d), n
    for n in (28, 31, 37, 46, 52):  # nose bridge, nose tip, eye corners, upper lip
        assert np.linalg.norm(moved[tpl.landmarks[n]]) < 0.05, n


def test_rotation_parameters_are_nonlinear_but_translations_linear(model):
    k_t = model.names.index("brow_raise_left")
    k_r = model.names.index("jaw_open")
    q = np.zeros(model.n_parameters)
    a = model.evaluate(q).jacobian
    q[k_t] = 5.0
    q[k_r] = 0.3
    b = model.evaluate(q).jacobian
    assert np.allclose(a[:, :, k_t], b[:, :, k_t])
    assert not np.allclose(a[:, :, k_r], b[:, :, k_r])


def test_default_parameters_name_distinct_parameters():
    names = [p.name for p in DEFAULT_PARAMETERS]
    assert len(names) == len(set(names))


def _mouth_probe(model):
    """Fine vertices 10 mm off the mid-line, just above and just below the mouth line (1.5-3 mm)."""
    fine = model.fine_rest
    points = {n: fine[i] for n, i in model.template.landmarks.items()}
    below, inside = mouth_line_distance(fine, points, model.frame)
    lateral = np.abs((fine @ model.frame)[:, 0] - (fine[model.template.landmarks[63]] @ model.frame)[0])
    near = (inside > 8.0) & (lateral < 12.0)
    return np.flatnonzero(near & (below < -1.5) & (below > -3.0)), np.flatnonzero(near & (below > 1.5) & (below < 3.0))


@pytest.mark.parametrize("name", ["jaw_open", "lower_lip_depress"])
def test_the_lips_separate_along_the_mouth_line_on_the_fine_mesh(name):
    # a real face's lower lip slides down against the upper one within ~2 mm of the mouth line: the fine
    # mesh's jaw and lower-lip parameters move the lower lip's first rows fully and leave the upper lip
    sharp = build_face_model(generic_face())
    smooth = build_face_model(generic_face(), lip_separation_mm=None)
    above, below = _mouth_probe(sharp)
    assert len(above) >= 5 and len(below) >= 5
    k = sharp.names.index(name)
    q = np.zeros(sharp.n_parameters)
    q[k] = 0.15 if name == "jaw_open" else 4.0
    moved = {}
    for label, m in (("sharp", sharp), ("smooth", smooth)):
        d = np.linalg.norm(m.fine(q) - m.fine_rest, axis=1)
        moved[label] = (np.median(d[above]), np.median(d[below]))
    up, down = moved["sharp"]
    assert up < 0.05 * down
    # the subdivided coarse weights (4.8 mm nodes) can't: the upper lip goes along by a fifth or more
    up_s, down_s = moved["smooth"]
    assert up_s > 0.2 * down_s


def test_the_upper_lip_raise_leaves_the_lower_lip():
    m = build_face_model(generic_face())
    above, below = _mouth_probe(m)
    q = np.zeros(m.n_parameters)
    q[m.names.index("upper_lip_raise")] = 3.0
    d = np.linalg.norm(m.fine(q) - m.fine_rest, axis=1)
    assert np.median(d[below]) < 0.05 * np.median(d[above])


def test_the_mouth_line_runs_through_the_outer_lip_corners(model):
    fine = model.fine_rest
    lm = model.template.landmarks
    points = {n: fine[i] for n, i in lm.items()}
    below, _ = mouth_line_distance(fine, points, model.frame)
    # the commissures lie on it (the lips meet there), the lips' midpoints on either side of it
    assert abs(below[lm[49]]) < 1e-9 and abs(below[lm[55]]) < 1e-9
    assert below[lm[52]] < -3.0 and below[lm[58]] > 3.0
    # without the outer corners the line ends on level at the inner-lip corners, 61 and 65
    inner = {n: p for n, p in points.items() if n not in (49, 55)}
    below_inner, _ = mouth_line_distance(fine, inner, model.frame)
    assert abs(below_inner[lm[55]] - ((fine[lm[55]] - fine[lm[65]]) @ model.frame[:, 1])) < 1e-9


def _jaw_motion(model, jaw: float = 0.15):
    """(landmarks, distance below the mouth line, face-frame x, displacement (mm) of each fine point at ``jaw``)."""
    fine = model.fine_rest
    lm = model.template.landmarks
    below, _ = mouth_line_distance(fine, {n: fine[i] for n, i in lm.items()}, model.frame)
    q = np.zeros(model.n_parameters)
    q[model.names.index("jaw_open")] = jaw
    return lm, below, fine @ model.frame[:, 0], np.linalg.norm(model.fine(q) - fine, axis=1)


def _medians_above_and_under(d, near, below, lo: float, hi: float):
    """Median displacement of the points of ``near`` between lo and hi mm above / below the mouth line."""
    above = np.flatnonzero(near & (below < -lo) & (below > -hi))
    under = np.flatnonzero(near & (below > lo) & (below < hi))
    assert len(above) >= 2 and len(under) >= 2
    return np.median(d[above]), np.median(d[under])


def test_the_skin_below_the_mouth_corners_goes_with_the_jaw():
    # the lower lip reaches the commissure: the skin just below the corners turns with the mandible, the
    # skin just above them stays (measured at 0.15 rad: 6.96 and 0.02 mm; the subdivided coarse weights
    # move them 3.68 and 1.55 mm)
    lm, below, x, d = _jaw_motion(build_face_model(generic_face()))
    _, _, _, d_smooth = _jaw_motion(build_face_model(generic_face(), lip_separation_mm=None))
    for n in (49, 55):
        near = np.abs(x - x[lm[n]]) < 2.0
        above, under = _medians_above_and_under(d, near, below, 1.5, 3.0)
        above_smooth, under_smooth = _medians_above_and_under(d_smooth, near, below, 1.5, 3.0)
        assert above < 0.05 * under
        assert under > 1.5 * under_smooth
        assert above_smooth > 0.2 * under_smooth


def test_the_lip_step_widens_beyond_the_corners():
    # 6 mm beside a corner, where the lips have joined, the skin 1-3 mm above the line's level goes part of
    # the way with the skin 1-3 mm below it (measured: 0.27 of it, 0.07 without the widening)
    ratios = {}
    for widening in (0.0, 0.8):
        lm, below, x, d = _jaw_motion(build_face_model(generic_face(), lip_corner_widening=widening))
        above, under = _medians_above_and_under(d, np.abs(x - (x[lm[55]] + 6.0)) < 1.5, below, 1.0, 3.0)
        ratios[widening] = above / under
    assert ratios[0.8] > 2.0 * ratios[0.0]
    with pytest.raises(ValueError, match="lip_corner_widening"):
        build_face_model(generic_face(), lip_corner_widening=-1.0)


def test_the_fine_weights_keep_the_rest_shape_and_far_regions(model):
    q = np.zeros(model.n_parameters)
    assert np.array_equal(model.fine_correction(q), np.zeros((model.template.n_fine, 3)))
    rng = np.random.default_rng(3)
    q = rng.uniform(-0.5, 0.5, model.n_parameters) * np.minimum(model.upper, 1.0)
    corr = model.fine_correction(q)
    fine = model.fine_rest
    lm = model.template.landmarks
    # nothing changes far from the mouth (eyes, forehead): only the lips' band carries a correction
    far = np.linalg.norm(fine - 0.5 * (fine[lm[49]] + fine[lm[55]]), axis=1) > 40.0
    assert np.abs(corr[far]).max() == 0.0
    assert np.abs(corr).max() > 0.1


def test_site_correction_is_the_fine_correction_with_its_jacobian(model):
    nc = model.template.n_coarse
    q = np.zeros(model.n_parameters)
    for name, value in (("jaw_open", 0.2), ("jaw_slide", 1.5), ("lower_lip_depress", 2.0), ("upper_lip_raise", -1.0)):
        q[model.names.index(name)] = value
    sc = model.site_correction(q, nc)
    full = np.zeros((nc, 3))
    full[sc.index] = sc.correction
    assert np.allclose(full, model.fine_correction(q)[:nc], atol=1e-12)
    assert np.abs(sc.correction).max() > 0.1  # coarse nodes on and beside the mouth line are among the sites
    eps = 1e-6
    for k in range(model.n_parameters):
        dq = np.zeros_like(q)
        dq[k] = eps
        fd = (model.site_correction(q + dq, nc).correction - model.site_correction(q - dq, nc).correction) / (2 * eps)
        assert np.allclose(sc.jacobian[:, :, k], fd, atol=1e-6), model.names[k]


def test_a_template_without_inner_lip_landmarks_keeps_the_subdivided_weights():
    from dataclasses import replace
    from types import MappingProxyType

    tpl = generic_face()
    lm = {n: i for n, i in tpl.landmarks.items() if not 61 <= n <= 68}
    m = build_face_model(replace(tpl, landmarks=MappingProxyType(lm)))
    q = np.zeros(m.n_parameters)
    q[m.names.index("jaw_open")] = 0.2
    assert np.array_equal(m.fine(q), np.asarray(tpl.subdivision @ m.coarse(q)) + m.detail)
