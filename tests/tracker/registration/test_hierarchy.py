"""The per-frame hierarchy against ground truth: marker errors, drift, bad input, failed frames."""

import numpy as np
import pytest

from rig.sim.subject import default_camera_matrix, landmarks_on_scan, make_sequence
from tracker.evaluate import closest_points_on_mesh, marker_errors
from tracker.registration import LandmarkError, ScanError, Tracker, TrackerConfig

#: The issue's accuracy bar: marker RMS over each synthetic sequence.
MARKER_RMS_MM = 0.5


def _track(seq, n=None, stages=("rigid", "global", "local"), texture=True):
    n = seq.n_frames if n is None else n
    tracker = Tracker()
    scan = seq.scan(0)
    frames = [tracker.initialize(scan.xyz, seq.landmarks(0), scan.texture if texture else None)]
    for t in range(1, n):
        scan = seq.scan(t)
        frames.append(tracker.track(scan.xyz, scan.texture if texture else None, stages=stages))
    return tracker, frames


def _errors(tracker, frames, seq):
    v = np.stack([f.fine_vertices for f in frames])
    return marker_errors(v, tracker.template.fine_faces, seq.markers[: len(frames)], seq.marker_names)


def test_head_motion_is_tracked_within_half_a_millimetre():
    seq = make_sequence("neutral", 10, rng=11)
    tracker, frames = _track(seq)
    err = _errors(tracker, frames, seq)
    assert err.rms <= MARKER_RMS_MM
    assert not any(f.failed for f in frames)
    assert all(f.residual_rms_mm < 0.35 for f in frames)  # 0.2 mm scan noise
    assert all(f.inlier_fraction > 0.85 for f in frames)
    f = frames[-1]
    assert f.fine_vertices.shape == (tracker.template.n_fine, 3)
    assert f.coarse_vertices.shape == (tracker.template.n_coarse, 3)
    assert {"rigid", "global", "local", "total"} <= set(f.timing_ms)


@pytest.mark.parametrize("kind", ["smile", "brows_up", "jaw_open", "mixed"])
def test_expression_markers_within_half_a_millimetre(kind):
    seq = make_sequence(kind, 12, rng=12, period_frames=24)
    tracker, frames = _track(seq)
    assert _errors(tracker, frames, seq).rms <= MARKER_RMS_MM


def test_the_mouth_corners_follow_the_opening_jaw():
    # the lower lip reaches the commissures: the skin at and just below the corners turns with the mandible
    # (measured 0.44 and 0.69 mm RMS; with the lips' step stopping 5-6 mm short of the corners, where the
    # model's weights follow a third of the jaw's motion: 1.03 and 0.62 mm)
    seq = make_sequence("jaw_open", 12, rng=12, period_frames=24)
    err = _errors(*_track(seq), seq)
    corners = [seq.marker_names.index(n) for n in ("mouth_corner_left", "mouth_corner_right")]
    assert np.all(err.rms_per_marker[corners] < 0.8), err.rms_per_marker[corners]


def test_the_texture_term_recovers_what_geometry_alone_cannot():
    # the skin slides along the surface in a smile: only the texture shows where to
    seq = make_sequence("smile", 12, rng=12, period_frames=24)
    with_texture = _errors(*_track(seq), seq)
    geometry_only = _errors(*_track(seq, texture=False), seq)
    corners = [seq.marker_names.index(n) for n in ("mouth_corner_left", "mouth_corner_right")]
    assert with_texture.rms <= MARKER_RMS_MM
    assert np.all(with_texture.rms_per_marker[corners] < 0.5 * geometry_only.rms_per_marker[corners])


def test_the_global_stage_s_texture_term_sees_the_mouth_corners_slide():
    # in a smile the corners slide along the surface (up, out and back): the distance to the scan barely
    # sees it, the first frame's texture at the coarse sites does (measured: corners 2.2 and 2.1 mm RMS with
    # the term, 4.6 and 4.7 mm without)
    seq = make_sequence("smile", 12, rng=12, period_frames=24)
    corners = [seq.marker_names.index(n) for n in ("mouth_corner_left", "mouth_corner_right")]
    rms = {}
    for weight in (0.5, 0.0):
        tracker = Tracker(config=TrackerConfig(global_texture_weight=weight))
        scan = seq.scan(0)
        frames = [tracker.initialize(scan.xyz, seq.landmarks(0), scan.texture)]
        for t in range(1, seq.n_frames):
            scan = seq.scan(t)
            frames.append(tracker.track(scan.xyz, scan.texture, stages=("rigid", "global")))
        assert not any(f.failed for f in frames)
        rms[weight] = _errors(tracker, frames, seq).rms_per_marker[corners]
    assert np.all(rms[0.5] < 0.6 * rms[0.0]), rms


@pytest.mark.slow
def test_a_fast_jaw_open_from_the_fringe_decode_within_half_a_millimetre():
    # the full simulated rig (fringe images rendered and decoded), the jaw opening in 12 frames; the landmarks
    # a detector would give (those with a scan point). Measured 0.477 mm (mouth_corner_left 1.30 mm RMS); 0.388
    # on the scans of the decoder before its hole filling took ~2% more pixels (lips, silhouettes: those are
    # 0.4 mm RMS from the truth), so this sequence is near the bar either way;
    # before the global stage's texture term and the stretch weights: 0.543 mm (mouth_corner_left 1.35 mm)
    seq = make_sequence("jaw_open", 12, rng=12, period_frames=24)
    scans = [seq.fringe_scan(t) for t in range(seq.n_frames)]
    tracker = Tracker()
    frames = [tracker.initialize(scans[0].xyz, landmarks_on_scan(seq.landmarks(0), scans[0].xyz), scans[0].texture)]
    frames += [tracker.track(s.xyz, s.texture) for s in scans[1:]]
    assert not any(f.failed for f in frames)
    assert _errors(tracker, frames, seq).rms <= MARKER_RMS_MM


def test_the_local_stage_never_makes_the_markers_worse_than_the_global_stage():
    for kind in ("smile", "mixed"):
        seq = make_sequence(kind, 10, rng=22, period_frames=20)
        full, glob = (_track(seq, stages=stages) for stages in (("rigid", "global", "local"), ("rigid", "global")))
        assert not any(f.failed for f in full[1] + glob[1]), kind  # an ablation's frames all count
        assert _errors(*full, seq).rms < _errors(*glob, seq).rms, kind


def test_each_stage_earns_its_place_on_an_expression():
    seq = make_sequence("jaw_open", 10, rng=13, period_frames=20)
    rms, surface = {}, {}
    for name, stages in {"full": ("rigid", "global", "local"), "global only": ("rigid", "global"),
                         "local only": ("rigid", "local")}.items():
        tracker, frames = _track(seq, stages=stages)
        rms[name] = _errors(tracker, frames, seq).rms
        surface[name] = np.median([f.residual_rms_mm for f in frames[1:]])
    # the global stage carries the correspondences, the local one brings the surface onto the scan
    assert rms["full"] < rms["local only"]
    assert surface["full"] < 0.8 * surface["global only"]


def test_empty_first_scan_is_a_clear_error():
    seq = make_sequence("neutral", 1, rng=14)
    xyz = np.full((480, 640, 3), np.nan, dtype=np.float32)
    with pytest.raises(ScanError, match="valid points"):
        Tracker().initialize(xyz, seq.landmarks(0))


def test_missing_landmarks_are_clear_errors_and_off_surface_ones_are_left_out_and_named():
    seq = make_sequence("neutral", 1, rng=15)
    xyz = seq.scan(0).xyz
    lm = seq.landmarks(0)
    with pytest.raises(LandmarkError, match="at least"):
        Tracker().initialize(xyz, {k: lm[k] for k in (31, 37, 46)})
    with pytest.raises(LandmarkError, match="none"):
        Tracker().initialize(xyz, {})
    moved = dict(lm)
    for k in (49, 55):
        moved[k] = [lm[k][0], lm[k][1], lm[k][2] - 25.0]
    first = Tracker().initialize(xyz, moved)  # a mistaken click doesn't stop the session
    assert "[49, 55] left out" in first.message
    assert not first.failed and first.residual_rms_mm < 0.35
    few = {k: lm[k] for k in (31, 37, 40, 43, 46, 49, 55)}
    for k in (49, 55):
        few[k] = moved[k]
    with pytest.raises(LandmarkError, match=r"\[49, 55\].*fewer than 6"):
        Tracker().initialize(xyz, few)


def test_tiny_scan_gives_a_flagged_frame_and_tracking_goes_on():
    seq = make_sequence("neutral", 4, rng=16)
    tracker = Tracker()
    frames = [tracker.initialize(seq.scan(0).xyz, seq.landmarks(0)), tracker.track(seq.scan(1).xyz)]
    tiny = np.full_like(seq.scan(2).xyz, np.nan)
    tiny[200:205, 300:305] = seq.scan(2).xyz[200:205, 300:305]
    bad = tracker.track(tiny)
    assert bad.failed and "scan" in bad.message
    assert np.all(np.isnan(bad.fine_vertices))
    frames.append(bad)
    frames.append(tracker.track(seq.scan(3).xyz))
    assert not frames[-1].failed
    err = _errors(tracker, frames, seq)
    assert np.nanmax(err.error[3]) < 1.0


def test_a_wrong_scan_is_flagged_not_carried_into_the_next_frames():
    seq = make_sequence("neutral", 5, rng=17)
    other = make_sequence("neutral", 1, rng=99, head_motion=False)
    tracker = Tracker()
    frames = [tracker.initialize(seq.scan(0).xyz, seq.landmarks(0)), tracker.track(seq.scan(1).xyz)]
    # a frame from another subject, 45 mm off to the side: the fit can't be good there
    wrong = other.scan(0).xyz + np.array([45.0, 0.0, 0.0], dtype=np.float32)
    f = tracker.track(wrong)
    assert f.failed or f.recovered
    frames.append(f)
    for t in (3, 4):
        frames.append(tracker.track(seq.scan(t).xyz))
    assert not frames[-1].failed
    err = _errors(tracker, frames, seq)
    assert np.nanmax(err.error[3:]) < 1.0


def test_a_large_hole_is_tracked_or_flagged_never_silently_wrong():
    seq = make_sequence("neutral", 3, rng=18)
    tracker = Tracker()
    frames = [tracker.initialize(seq.scan(0).xyz, seq.landmarks(0)), tracker.track(seq.scan(1).xyz)]
    holed = seq.scan(2).xyz.copy()
    holed[:, :300] = np.nan  # the subject's right half of the face is missing
    f = tracker.track(holed)
    frames.append(f)
    err = _errors(tracker, frames, seq)
    assert f.failed or np.nanmax(err.error[2]) < 1.0


@pytest.mark.slow
def test_no_marker_error_growth_over_300_frames():
    # Like for like: the expression repeats every 60 frames and the head path (+-10 degrees, +-20 mm) every
    # 120, so frames t and t + 240 show the same face in the same pose; only drift can make a marker's error
    # grow from the first to the last period. (With an aperiodic head path, errors that depend on the pose,
    # e.g. the nose tip's at +7 degrees of yaw, read as growth. The mixed sequence's second ramp starts from
    # zero a quarter period in, so frames 1..15 have no like later on and are left out.)
    seq = make_sequence("mixed", 300, rng=19, period_frames=60, head_period_frames=120)
    tracker, frames = _track(seq)
    err = _errors(tracker, frames, seq)
    assert not any(f.failed for f in frames)
    first = np.nanmean(err.error[16:60], axis=0)
    last = np.nanmean(err.error[256:300], axis=0)
    growth = dict(zip(err.names, np.round(last - first, 3).tolist()))
    # measured: every marker within -0.037 (mouth_corner_left, its mean 1.36 -> 1.32 mm) .. +0.013 mm (before the
    # global stage's texture term: mouth_corner_left +0.21 mm, its mean 1.90 -> 2.11 mm)
    assert np.all(last - first < 0.1), growth


def test_resume_carries_on_from_a_frame_tracked_elsewhere():
    """A second tracker (a restarted worker), initialized on the first scan and resumed from the
    first tracker's frame 2, tracks frame 3 as the first one does (no texture: nothing else is carried)."""
    seq = make_sequence("smile", 4, rng=3)
    scans = [seq.scan(t) for t in range(4)]
    a, b = Tracker(), Tracker()
    landmarks = seq.landmarks(0)
    a.initialize(scans[0].xyz, landmarks)
    b.initialize(scans[0].xyz, landmarks)
    for t in (1, 2):
        r = a.track(scans[t].xyz)
    with pytest.raises(ValueError, match="fine_vertices"):
        b.resume(r.parameters, r.rotation, r.translation, r.fine_vertices[:10])
    b.resume(r.parameters, r.rotation, r.translation, r.fine_vertices)
    ra, rb = a.track(scans[3].xyz), b.track(scans[3].xyz)
    assert not ra.failed and not rb.failed
    # the same state, the same result (tracking frame 3 from frame 0's state instead differs by 0.14 mm)
    np.testing.assert_allclose(rb.fine_vertices, ra.fine_vertices, atol=1e-4)
    with pytest.raises(RuntimeError, match="initialize"):
        Tracker().resume(r.parameters, r.rotation, r.translation, r.fine_vertices)


def test_the_first_fit_reaches_a_chin_without_neck_or_lower_lip_landmarks():
    # what the fringe decoder leaves on some frames: no neck below the chin, the lower lip in a hole (its
    # landmarks dropped); the chin must still come onto the scan (the narrow bands of the first frame's
    # middle levels are wide enough), or every later frame tracks the wrong skin there
    seq = make_sequence("neutral", 1, rng=12)
    scan = seq.scan(0)
    xyz = scan.xyz.copy()
    chin = seq.markers[0, seq.marker_names.index("chin")]
    k = default_camera_matrix()
    row = int(k[1, 1] * chin[1] / chin[2] + k[1, 2])
    xyz[row + 24:] = np.nan  # nothing from ~12 mm below the chin marker
    landmarks = {n: p for n, p in seq.landmarks(0).items() if not 56 <= n <= 68 or n in (61, 65)}
    first = Tracker().initialize(xyz, landmarks, scan.texture)
    v = first.fine_vertices.astype(np.float64)
    near = np.linalg.norm(v - chin, axis=1) < 8.0
    _, dist = closest_points_on_mesh(seq.vertices(0), seq.face.faces, v[near])
    # with 3 / 2 mm bands at the 5 / 2.5 mm levels: median 1.0 mm, a third within 0.5 mm
    assert np.median(dist) < 0.2
    assert np.mean(dist < 0.5) > 0.9


def test_the_texture_samples_of_each_local_level_come_from_the_mesh_level_the_config_names():
    from tracker.bench import BEFORE_SPEED_CONFIG

    default = Tracker()
    nc, nf = default.template.n_coarse, default.template.n_fine
    n1 = default._n_level1
    assert nc < n1 < nf
    # before issue 17: the finest local level samples the texture of every fine vertex
    assert Tracker(config=BEFORE_SPEED_CONFIG)._texture_counts == (nc, n1, nf)
    one = Tracker(config=TrackerConfig(local_texture_mesh_levels=(0, 1, 1)))
    assert one._texture_counts == (nc, n1, n1) and one._n_textured == n1
    with pytest.raises(ValueError, match="expected one mesh level per local level"):
        Tracker(config=TrackerConfig(local_texture_mesh_levels=(0, 1)))
    with pytest.raises(ValueError, match="local_texture_mesh_levels"):
        TrackerConfig(local_texture_mesh_levels=(0, 1, 3))
