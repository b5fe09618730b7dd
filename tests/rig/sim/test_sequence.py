"""The simulated subject in time: it plays the synthetic sequence's frames, interpolated between them."""

import numpy as np
import pytest

from rig.sim.sequence import SequenceScene, subject_scene
from rig.sim.subject import make_sequence


@pytest.fixture(scope="module")
def scene():
    return SequenceScene(make_sequence("smile", 4, rng=2, period_frames=4), frame_rate=40.0, start_time=1.0)


def test_at_frame_times_the_scene_is_the_sequence_frame(scene):
    seq = scene.sequence
    for k in range(4):
        t = 1.0 + k / 40.0
        np.testing.assert_allclose(scene.mesh_at(t).vertices, seq.vertices(k), atol=1e-9)
        np.testing.assert_allclose(scene.markers_at(t), seq.markers[k], atol=1e-9)


def test_between_frames_vertices_and_markers_are_interpolated(scene):
    seq = scene.sequence
    t = 1.0 + 1.25 / 40.0
    np.testing.assert_allclose(scene.vertices_at(t), 0.75 * seq.vertices(1) + 0.25 * seq.vertices(2), atol=1e-9)
    # markers are barycentric on the mesh: they interpolate with it exactly
    np.testing.assert_allclose(scene.markers_at(t), 0.75 * seq.markers[1] + 0.25 * seq.markers[2], atol=1e-9)
    assert scene.frame_at(t) == pytest.approx(1.25)


def test_before_the_start_and_after_the_end_the_subject_holds_still(scene):
    seq = scene.sequence
    np.testing.assert_allclose(scene.vertices_at(0.0), seq.vertices(0))
    np.testing.assert_allclose(scene.vertices_at(100.0), seq.vertices(3))


def test_landmarks_are_the_sequence_landmarks(scene):
    lm = scene.landmarks_at(1.0 + 2 / 40.0)
    truth = scene.sequence.landmarks(2)
    assert set(lm) == set(truth)
    np.testing.assert_allclose(np.array([lm[k] for k in sorted(lm)]), np.array([truth[k] for k in sorted(truth)]))


def test_subject_scene_is_reproducible_from_its_description():
    a = subject_scene({"n_frames": 3, "seed": 4, "period_frames": 3})
    b = subject_scene(a.description)
    np.testing.assert_array_equal(a.vertices_at(0.03), b.vertices_at(0.03))
    with pytest.raises(ValueError, match="unknown keys"):
        subject_scene({"colour": "blue"})
