"""The generic face model: meshes, landmarks, regions, parameters and their analytic Jacobians."""

import numpy as np
import pytest

from tracker.model import DEFAULT_PARAMETERS, build_face_model, generic_face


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
