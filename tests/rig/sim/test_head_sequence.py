"""ICT subjects for the tracker: expression kinds, markers off the landmarks, clicked landmarks, scans.

Tests that need the ICT-FaceKit head model are skipped, with the reason, when FACETRACK_DATA does not
name the data folder holding ict-facekit/ict_head.npz.
"""


import numpy as np
import pytest

from rig.sim.head_sequence import (HEAD_KINDS, HEAD_MARKER_NAMES, MIN_MARKER_LANDMARK_MM, head_expression_weights,
                                   make_head_sequence)
from rig.sim.heads import REGIONS
from tests.data import ict_head_path


def test_every_kind_starts_neutral_and_stays_within_the_shapes_range():
    for kind in HEAD_KINDS:
        w = head_expression_weights(kind, 40, 40, rng=0)
        assert len(w) == 40 and w[0] == {}
        assert all(0.0 <= v <= 1.0 for f in w for v in f.values()), kind
        assert max(max(f.values(), default=0.0) for f in w) > 0.3, kind


def test_the_kinds_move_different_shapes():
    active = {k: frozenset(n for f in head_expression_weights(k, 40, 40, rng=1) for n, v in f.items() if v > 0.05)
              for k in HEAD_KINDS}
    assert len(set(active.values())) == len(HEAD_KINDS)
    assert {"jawOpen", "mouthFunnel", "mouthPucker"} <= active["talk"]
    assert {"cheekPuff_L", "cheekPuff_R"} <= active["cheek_puff"]
    assert {"browDown_L", "browDown_R", "browInnerUp_L"} <= active["brows"]  # raised, then lowered
    assert "mouthSmile_L" in active["smile_one_side"] and "mouthSmile_R" not in active["smile_one_side"]
    assert "browOuterUp_R" in active["brow_one_side"] and "browOuterUp_L" not in active["brow_one_side"]


def test_talk_is_syllables_not_one_slow_opening():
    jaw = np.array([f.get("jawOpen", 0.0) for f in head_expression_weights("talk", 40, 40, rng=2)])
    peaks = np.flatnonzero((jaw[1:-1] > jaw[:-2]) & (jaw[1:-1] >= jaw[2:]) & (jaw[1:-1] > 0.05))
    assert len(peaks) >= 4  # syllables of 4-8 frames
    assert 0.05 < jaw.max() <= 0.45  # speech, not a yawn


def test_bad_kind_or_counts_are_refused():
    with pytest.raises(ValueError, match="kind"):
        head_expression_weights("yawn", 10)
    with pytest.raises(ValueError, match="n_frames"):
        head_expression_weights("smile", 0)


@pytest.fixture(scope="module")
def model():
    path = ict_head_path()
    from rig.sim.heads import HeadModel

    return HeadModel(path)


@pytest.mark.realdata
def test_markers_are_on_the_face_skin_and_off_the_landmarks(model):
    for seed in range(4):
        seq = make_head_sequence(model, "smile", 3, rng=seed)
        assert seq.marker_names == HEAD_MARKER_NAMES
        corners = seq.faces[seq.marker_points.triangles]
        assert np.all(seq.region[corners] == REGIONS.index("face"))
        assert np.all(seq.marker_landmark_distance() >= MIN_MARKER_LANDMARK_MM)


def _head_frame_markers(seq):
    """(T, M, 3) the true markers in the head frame (the head's motion taken out)."""
    out = []
    for t in range(seq.n_frames):
        r, tr = seq.poses[t][:3, :3], seq.poses[t][:3, 3]
        out.append((seq.markers[t] - tr) @ r)
    return np.stack(out)


@pytest.mark.realdata
def test_the_kinds_move_the_markers_they_should(model):
    names = HEAD_MARKER_NAMES

    def peak(kind, marker):
        m = _head_frame_markers(make_head_sequence(model, kind, 40, rng=5))
        return float(np.linalg.norm(m[:, names.index(marker)] - m[0, names.index(marker)], axis=1).max())

    assert peak("smile", "beside_mouth_left") > 4.0 > peak("brows", "beside_mouth_left")
    assert peak("brows", "above_brow_left") > 4.0 > peak("smile", "above_brow_left")
    assert peak("jaw_open", "chin") > 15.0 > 5.0 > peak("smile", "chin")
    assert peak("cheek_puff", "lower_cheek_left") > 5.0
    assert peak("smile_one_side", "beside_mouth_left") > 3 * peak("smile_one_side", "beside_mouth_right")


@pytest.mark.realdata
def test_landmarks_carry_the_error_asked_for(model):
    seq = make_head_sequence(model, "brows", 2, rng=6)
    truth = seq.true_landmarks(0)
    exact = seq.landmarks(0)
    assert sorted(exact) == list(range(18, 69))
    assert np.allclose([exact[n] for n in exact], truth[17:])
    errors = np.concatenate([np.array([v for v in seq.landmarks(0, 2.0, rng=k).values()]) - truth[17:]
                             for k in range(40)])
    assert np.allclose(errors.std(axis=0), 2.0, rtol=0.08)  # 2040 draws per axis
    assert abs(errors.mean()) < 0.1


@pytest.mark.realdata
def test_a_direct_scan_sees_the_markers_and_only_seen_landmarks_are_given(model):
    from scipy.spatial import cKDTree

    seq = make_head_sequence(model, "talk", 2, rng=7)
    xyz = seq.scan(0).xyz.reshape(-1, 3)
    pts = xyz[np.all(np.isfinite(xyz), axis=1)]
    d, _ = cKDTree(pts).query(seq.markers[0])
    assert np.all(d < 1.5)
    hidden = np.full((480, 640, 3), np.nan, np.float32)
    assert seq.landmarks(0, 2.0, rng=0, xyz=hidden) == {}
    assert len(seq.landmarks(0, 2.0, rng=0, xyz=seq.scan(0).xyz)) >= 40
