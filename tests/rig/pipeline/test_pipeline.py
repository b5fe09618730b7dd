"""The pipeline end to end, with real processes and sockets: live, replay, a killed worker.

A live session of the simulated rig (a synthetic smile, 4 sets of 3 frames) is
recorded and tracked; the recording is then tracked offline (decoded and
tracked in this process) and replayed through the pipeline. Sessions take
10-40 s each on two cores (rendering ~0.13 s per camera frame, tracking
~0.2 s per 3D frame, process start-up): marked slow.
"""

import os
import signal
import time
import zlib

import numpy as np
import pytest

from rig.capture import SetAssembler
from rig.decode import Decoder
from rig.pipeline import Pipeline
from rig.record import Recording
from rig.sim.sequence import subject_scene
from rig.sim.subject import landmarks_on_scan
from tracker.evaluate import marker_errors
from tracker.registration.hierarchy import track_sequence
from tracker.worker import tracking_texture

pytestmark = pytest.mark.slow

SUBJECT = {"kind": "smile", "n_frames": 60, "seed": 5, "period_frames": 40}
N_SETS = 4


def _run(pipeline, timeout_s=300.0, on_event=None):
    sub = pipeline.subscribe(maxsize=1000)
    pipeline.start()
    events = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        e = sub.get(timeout=0.2)
        if e is not None:
            events.append(e)
            if on_event is not None:
                on_event(e)
        if pipeline.wait(0) and e is None:
            break
    assert pipeline.wait(5), f"the session did not end within {timeout_s} s: {pipeline.status()}"
    return events


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    d = tmp_path_factory.mktemp("live")
    p = Pipeline("simulated", n_sets=N_SETS, subject=SUBJECT, recording_path=d / "rec.h5",
                 results_path=d / "results.h5", seed=1)
    events = _run(p)
    return p, events, d


def _offline(recording_path):
    """Decode and track the recording in this process, the way the pipeline should."""
    with Recording.open(recording_path) as rec:
        frames = list(rec.iter_frames())
        decoder = Decoder(rec.calibration, rec.spec)
        assembler = SetAssembler(rec.spec.n_patterns, rec.spec.shifts)
        exposure_s = rec.settings["camera_settings"]["exposure_us"] * 1e-6
        subject = rec.settings["subject"]
    sets = [s for f in frames for s in assembler.push(f)] + assembler.finish()
    scans = [decoder.decode(s.images) for s in sets]
    times = [float(np.mean(s.timestamps)) + exposure_s / 2 for s in sets]
    return sets, scans, times, subject_scene(subject)


def test_live_session_records_every_frame_and_tracks_every_set(live):
    p, events, d = live
    s = p.status().to_dict()
    assert s["state"] == "finished", s["error"]
    with Recording.open(d / "rec.h5") as rec:
        assert rec.complete and rec.n_frames == 3 * N_SETS
        assert rec.trigger_indices.tolist() == list(range(3 * N_SETS))
    r = p.results()
    assert r.complete and r.frame_index.tolist() == list(range(N_SETS))
    assert not r.failed.any() and np.all(r.residual_rms_mm < 0.5)
    assert r.vertices.shape[1:] == (len(np.unique(r.faces)), 3) or r.faces.max() < r.vertices.shape[1]
    assert s["drops"]["lossless"] == 0 and s["drops"]["capture_dropped"] == 0 and s["drops"]["malformed"] == 0
    assert s["frames_recorded"] == 3 * N_SETS and s["results"] == N_SETS and s["worker"]["restarts"] == 0
    assert s["latency_ms"]["p50"] > 0 and s["latency_ms"]["p99"] >= s["latency_ms"]["p50"]
    results = [e for e in events if e.kind == "result"]
    assert [e.data["set_index"] for e in results] == list(range(N_SETS))
    assert results[0].data["faces"] is not None and results[-1].data["vertices"].shape == r.vertices.shape[1:]
    previews = [e for e in events if e.kind == "preview"]
    assert previews and previews[0].data["texture"].shape == (240, 320) and previews[0].data["texture"].dtype == np.uint8
    assert len(previews) + s["drops"]["preview"] == N_SETS  # every preview arrived or was counted as dropped
    assert {e.data["state"] for e in events if e.kind == "state"} >= {"running", "finished"}


def test_live_marker_errors_match_offline_tracking_of_the_recording(live):
    p, _, d = live
    sets, scans, times, scene = _offline(d / "rec.h5")
    r = p.results()
    # the same scans: the worker's CRC of what it received is the CRC of the offline decode
    assert r.scan_crc32.tolist() == [zlib.crc32(s.xyz.data) & 0xFFFFFFFF for s in scans]
    np.testing.assert_allclose(r.set_time, times, atol=1e-9)
    landmarks = landmarks_on_scan(scene.landmarks_at(times[0]), scans[0].xyz)
    offline = track_sequence([s.xyz for s in scans], landmarks,
                             textures=[tracking_texture(s.xyz, s.texture) for s in scans])
    truth = np.stack([scene.markers_at(t) for t in times])
    live_err = marker_errors(r.vertices, r.faces, truth, scene.marker_names)
    off_err = marker_errors(offline.vertices, offline.faces, truth, scene.marker_names)
    # same scans, same tracker: the same errors (to float noise of the BLAS)
    np.testing.assert_allclose(live_err.error, off_err.error, atol=0.02)
    assert abs(live_err.rms - off_err.rms) < 0.01
    assert live_err.rms < 1.5  # the paper's markers: ~1 mm


def test_replay_gives_the_same_scans_and_meshes_as_the_live_session(live, tmp_path):
    p, _, d = live
    replay = Pipeline(str(d / "rec.h5"), results_path=tmp_path / "replay.h5")
    _run(replay)
    s = replay.status().to_dict()
    assert s["state"] == "finished", s["error"]
    a, b = p.results(), replay.results()
    assert b.frame_index.tolist() == a.frame_index.tolist()
    assert b.scan_crc32.tolist() == a.scan_crc32.tolist()  # bit-identical scans
    np.testing.assert_allclose(b.vertices, a.vertices, atol=0.02)
    assert s["drops"]["lossless"] == 0


def test_a_replay_without_landmarks_finds_the_face_and_tracks_every_set(live, tmp_path):
    p, _, d = live
    replay = Pipeline(str(d / "rec.h5"), results_path=tmp_path / "auto.h5", landmarks="auto")
    _run(replay)
    s = replay.status().to_dict()
    assert s["state"] == "finished", s["error"]
    r = replay.results()
    assert r.frame_index.tolist() == list(range(N_SETS)) and not r.failed.any()
    assert np.all(r.residual_rms_mm < 0.5)
    assert s["drops"]["skipped_before_init"] == 0 and s["worker"]["stats"]["face"] == "tracking"


def test_a_record_only_session_counts_the_sets_it_decodes_for_the_preview(tmp_path):
    """Without tracking only the previews' sets are decoded: those decodes are the session's
    decoded sets (its decode rate and time), the others are recorded undecoded."""
    p = Pipeline("simulated", n_sets=N_SETS, subject=SUBJECT, recording_path=tmp_path / "rec.h5", track=False,
                 preview_every=2, seed=1)
    events = _run(p)
    s = p.status().to_dict()
    assert s["state"] == "finished", s["error"]
    previews = [e for e in events if e.kind == "preview"]
    assert s["sets"] == N_SETS and s["frames_recorded"] == 3 * N_SETS and s["results"] == 0
    assert len(previews) == N_SETS // 2
    assert s["decode_ms_mean"] is not None and s["decode_ms_mean"] > 0
    assert s["decode_fps"] > 0 and s["decode_failed"] == 0


def test_a_stop_right_after_the_start_starts_no_worker_and_ends_at_once(tmp_path):
    """A stop asked before the decoder process is ready (its first second): nothing is captured, so no
    tracking worker is started, none is left for the supervisor to wait out, and the session ends."""
    p = Pipeline("simulated", n_sets=None, subject=SUBJECT, recording_path=tmp_path / "rec.h5",
                 results_path=tmp_path / "results.h5", seed=1)
    p.start()
    p.stop()  # the decoder process is still starting: its "ready" comes after the stop
    assert p.wait(120), p.status()
    s = p.status()
    assert s.state == "finished", s.error
    assert s.worker.pids == () and s.results == 0 and s.frames_captured == 0
    assert p.results().frame_index.size == 0


def test_a_killed_worker_is_restarted_and_a_stopped_session_loses_nothing(tmp_path):
    """Capture until stopped; SIGKILL the worker after the second result; stop after the fourth."""
    p = Pipeline("simulated", n_sets=None, subject=SUBJECT, recording_path=tmp_path / "rec.h5",
                 results_path=tmp_path / "results.h5", seed=1, heartbeat_timeout_s=3.0)
    killed = []
    n_results = []

    def on_event(e):
        if e.kind != "result":
            return
        n_results.append(e.data["set_index"])
        if len(n_results) == 2 and not killed:
            pid = p.worker_pid
            if pid is not None:
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
        if len(n_results) == 4:
            p.stop()  # returns at once; the session drains what was captured

    _run(p, on_event=on_event)
    s = p.status().to_dict()
    assert killed and s["state"] == "finished", s["error"]
    assert s["worker"]["restarts"] == 1 and s["worker"]["pids"][0] == killed[0] and len(s["worker"]["pids"]) == 2
    n_sets = s["sets"]
    assert n_sets >= 4 and s["scans_sent"] == n_sets
    r = p.results()
    assert r.frame_index.tolist() == list(range(n_sets))  # every 3D frame captured was tracked, once
    # the first two by the first worker, the rest by the new one (it resumed from the last frame tracked)
    assert r.generation[:2].tolist() == [0, 0] and r.generation[-1] == 1
    # a set the decoder made no point cloud of (the marker not found) is a failed frame, flagged; every other
    # frame is tracked, the ones after the restart too
    assert r.scan_ok.sum() >= 3 and r.failed.tolist() == (~r.scan_ok).tolist()
    assert s["failed_frames"] == s["decode_failed"] == int((~r.scan_ok).sum())
    assert np.all(r.residual_rms_mm[r.scan_ok] < 0.5)
    assert s["drops"]["lossless"] == 0 and s["resent"] >= 1
    with Recording.open(tmp_path / "rec.h5") as rec:  # the recording lost nothing
        assert rec.complete and rec.n_frames == s["frames_captured"]
        assert rec.trigger_indices.tolist() == list(range(rec.n_frames))
        assert rec.n_frames >= 3 * n_sets
