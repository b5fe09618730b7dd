"""Synthetic sequences: scans by the full simulated rig (fringes rendered and decoded) against the truth."""

import numpy as np
import pytest

from rig.sim.subject import landmarks_on_scan, make_sequence
from tracker.evaluate import closest_points_on_mesh, marker_errors
from tracker.registration import Tracker

#: The issue's accuracy bar: marker RMS over each synthetic sequence.
MARKER_RMS_MM = 0.5


def test_a_fringe_scan_lies_on_the_subjects_surface_with_the_rigs_noise():
    seq = make_sequence("smile", 3, rng=12, period_frames=8)
    scan = seq.fringe_scan(2)
    assert scan.decoded, scan.message
    ok = np.isfinite(scan.xyz[..., 2])
    # the face fills a good part of the 640x480 image (0.5 mm per pixel at 800 mm)
    assert ok.sum() > 50_000
    assert np.all(np.isfinite(scan.texture[ok]))
    assert 0.0 <= np.nanmin(scan.texture) and np.nanmax(scan.texture) <= 1.0
    pts = scan.xyz[ok][:: max(1, int(ok.sum()) // 1500)]
    _, dist = closest_points_on_mesh(seq.vertices(2), seq.face.faces, pts)
    # 0.2 mm depth noise: most points within a few tenths of a mm of the true surface at that frame
    assert np.median(dist) < 0.25
    assert np.mean(dist < 1.0) > 0.97


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["smile", "jaw_open", "mixed"])
def test_markers_on_fringe_decoded_scans_within_half_a_millimetre(kind):
    # the jaw opening (jaw_open, mixed): the decoder leaves the opened lower lip out (an undecoded band above
    # it) and sees the inside of the mouth behind it, and the projector beside the camera shades the face
    # differently as the head turns
    n = 8
    seq = make_sequence(kind, n, rng=12, period_frames=16)
    scans = [seq.fringe_scan(t) for t in range(n)]
    tracker = Tracker()
    # the projector's shadow (beside the nose) leaves some landmarks without scan points: a detector wouldn't
    # give them
    frames = [tracker.initialize(scans[0].xyz, landmarks_on_scan(seq.landmarks(0), scans[0].xyz), scans[0].texture)]
    frames += [tracker.track(s.xyz, s.texture) for s in scans[1:]]
    # a frame whose decode failed (e.g. the projector's marker not found) must be flagged, never tracked
    assert all(f.failed for f, s in zip(frames, scans) if not s.decoded)
    assert sum(f.failed for f in frames) <= sum(not s.decoded for s in scans)
    v = np.stack([f.fine_vertices for f in frames])
    err = marker_errors(v, tracker.template.fine_faces, seq.markers, seq.marker_names)
    assert err.rms <= MARKER_RMS_MM


def test_a_periodic_head_path_repeats_pose_and_expression():
    seq = make_sequence("mixed", 250, rng=3, period_frames=60, head_period_frames=120)
    for t in (20, 59, 100):
        assert np.allclose(seq.rotations[t], seq.rotations[t + 120], atol=1e-12)
        assert np.allclose(seq.translations[t], seq.translations[t + 120], atol=1e-9)
        assert np.allclose(seq.vertices(t), seq.vertices(t + 120), atol=1e-9)
    # still the head motion: up to 10 degrees and 20 mm, not standing still
    yaw = np.degrees(np.arcsin(np.clip(seq.rotations[:, 0, 2], -1, 1)))
    assert 3.0 < np.abs(yaw).max() <= 10.5
    shift = np.abs(seq.translations - seq.translations[0]).max(axis=0)
    assert np.all(shift <= 20.0 + 1e-9) and shift.max() > 5.0


def test_landmarks_without_scan_points_are_left_out():
    seq = make_sequence("neutral", 1, rng=4)
    scan = seq.scan(0)
    lm = seq.landmarks(0)
    assert set(landmarks_on_scan(lm, scan.xyz)) == set(lm)
    holed = scan.xyz.copy()
    nose = np.asarray(lm[31])
    near = np.linalg.norm(np.nan_to_num(holed, nan=1e9) - nose, axis=-1) < 6.0
    holed[near] = np.nan
    kept = landmarks_on_scan(lm, holed)
    assert 31 not in kept and 37 in kept and 49 in kept
