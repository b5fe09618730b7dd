"""``rig batch`` on a LocalCluster of 2 workers over 4 small recordings of the simulated rig.

The recordings (3 sets each) are cut from one rendering of a synthetic smile. The batch's meshes are
compared with ``rig replay`` of each recording (bit for bit: the same scans through the same tracker,
one thread everywhere); a second run skips them all; a corrupt and a truncated recording are reported
while the others complete; a worker killed in a task gets the task retried, and the batch completes;
the summary's figures are those of the results files. About a minute of rendering and tracking on two
free cores, more on a busy machine: marked slow.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from rig.batch import THREAD_ENV, local_cluster, plan_batch, run_batch
from rig.batch.bench import make_recordings
from rig.cli import main
from rig.pipeline.results import load_results
from rig.record import Recording

distributed = pytest.importorskip("distributed", reason="rig batch needs dask[distributed] (the batch extra)")

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

N_RECORDINGS, N_SETS = 4, 3


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    return make_recordings(tmp_path_factory.mktemp("recordings"), N_RECORDINGS, N_SETS, seed=1)


@pytest.fixture(scope="module")
def client():
    with local_cluster(2, dashboard_address=None) as cluster, distributed.Client(cluster) as c:
        c.wait_for_workers(2)
        yield c


@pytest.fixture(scope="module")
def first_batch(recordings, client, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    seen = []
    report = run_batch(plan_batch([recordings[0].parent], out), client=client, progress=seen.append, poll_s=0.1)
    return out, report, seen


def _partials(folder, tasks_only: bool = False):
    """The partial files under ``folder``; ``tasks_only``: the tasks' partial results
    (``.NAME.HOST-PID.partial``) alone, not the results writer's own short-lived
    ``..NAME.HOST-PID.partial.PID.partial`` while it creates one."""
    return sorted(p.name for p in folder.rglob(".*.partial") if not (tasks_only and p.name.startswith("..")))


def test_every_recording_is_tracked_on_the_workers(first_batch, client):
    out, report, _ = first_batch
    assert report.ok and report.count("tracked") == N_RECORDINGS and report.n_workers == 2
    workers = {s.worker for s in report.summaries}
    assert workers <= set(client.scheduler_info()["workers"]) and len(workers) == 2  # both took part
    assert _partials(out) == []
    assert json.loads((out / "summary.json").read_text()) == [s.to_dict() for s in report.summaries]


def test_the_progress_counts_recordings_and_frames_as_they_go(first_batch):
    _, report, seen = first_batch
    assert seen[-1].done == seen[-1].total == N_RECORDINGS and seen[-1].frames == N_RECORDINGS * N_SETS
    assert [p.done for p in seen] == sorted(p.done for p in seen)
    assert [p.frames for p in seen] == sorted(p.frames for p in seen)  # the running tasks' frames count too
    assert seen[-1].frames_tracked == sum(s.frames_tracked for s in report.summaries)
    assert all(p.eta_s is None for p in seen if p.done == 0) and seen[-1].eta_s == 0


def test_the_meshes_are_those_of_rig_replay(first_batch, recordings, tmp_path):
    out, _, _ = first_batch
    env = {**os.environ, **THREAD_ENV}  # the replay's processes: one thread, as the batch's workers
    replays = {rec: subprocess.Popen([sys.executable, "-m", "rig.cli", "replay", str(rec), "--results",
                                      str(tmp_path / f"replay_{rec.name}")], env=env, stdout=subprocess.DEVNULL)
               for rec in recordings}  # the four at once: their start-up overlaps
    for rec, proc in replays.items():
        assert proc.wait(timeout=600) == 0, f"rig replay {rec} failed"
    for rec in recordings:
        a, b = load_results(out / rec.name), load_results(tmp_path / f"replay_{rec.name}")
        assert a.complete and b.complete
        assert a.frame_index.tolist() == b.frame_index.tolist() == list(range(a.frame_index[0], a.frame_index[0]
                                                                                + N_SETS))
        assert a.scan_crc32.tolist() == b.scan_crc32.tolist()  # the same scans
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
        np.testing.assert_array_equal(a.parameters, b.parameters)
        np.testing.assert_array_equal(a.residual_rms_mm, b.residual_rms_mm)


def test_the_summary_figures_are_those_of_the_results_files(first_batch):
    out, report, _ = first_batch
    for s in report.summaries:
        r = load_results(s.results)
        with Recording.open(s.recording) as rec:
            n_sets = rec.n_frames // rec.spec.n_patterns
        assert s.frames == n_sets == N_SETS and s.frames_tracked == int((~r.failed).sum())
        assert s.frames_failed == s.frames - s.frames_tracked == 0
        assert s.residual_rms_mm_median == float(np.median(r.residual_rms_mm[~r.failed]))
        assert 0 < s.decode_seconds + s.track_seconds < s.seconds and s.error is None
        assert r.session["recording"] == str(s.recording) and r.session["calibration"] is None
    rows = (out / "summary.csv").read_text().splitlines()
    assert rows[0].startswith("recording,results,status,frames,frames_tracked,frames_failed,residual_rms_mm_median,")
    assert len(rows) == 1 + N_RECORDINGS


def test_a_second_run_skips_them_all(first_batch, recordings, client, capsys):
    out, _, _ = first_batch
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*.h5")}
    code = main(["batch", str(recordings[0].parent), "--out", str(out), "--scheduler", client.scheduler.address])
    assert code == 0
    assert f"skipped {N_RECORDINGS} up to date" in capsys.readouterr().out
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.h5")} == before
    rows = json.loads((out / "summary.json").read_text())
    assert [r["status"] for r in rows] == ["skipped"] * N_RECORDINGS
    assert all(r["frames_tracked"] == N_SETS and r["residual_rms_mm_median"] > 0 for r in rows)


def test_a_notebook_submits_to_its_own_client(recordings, client, tmp_path):
    from rig.batch import RecordingSummary, submit

    plan = plan_batch([recordings[3]], tmp_path / "nb")
    (summary,) = client.gather(submit(client, plan))
    assert isinstance(summary, RecordingSummary) and summary.status == "tracked" and summary.frames == N_SETS
    assert summary.worker in client.scheduler_info()["workers"] and load_results(summary.results).complete


def test_a_calibration_given_is_used_and_its_change_makes_the_results_stale(first_batch, recordings, client,
                                                                            tmp_path):
    from rig.calibration import save_calibration

    with Recording.open(recordings[0]) as rec:
        cal = tmp_path / "corrected.yaml"
        save_calibration(rec.calibration, cal)  # the same numbers: the same meshes
    out = tmp_path / "out"
    (s,) = run_batch(plan_batch([recordings[0]], out, calibration=cal), client=client).summaries
    assert s.status == "tracked"
    r = load_results(s.results)
    assert r.session["calibration"] == str(cal.resolve())
    np.testing.assert_array_equal(r.vertices, load_results(first_batch[0] / recordings[0].name).vertices)
    assert plan_batch([recordings[0]], out, calibration=cal).to_run == ()  # up to date with that calibration
    assert len(plan_batch([recordings[0]], out).to_run) == 1  # not with the recording's own
    later = os.stat(s.results).st_mtime_ns + 10**9
    os.utime(cal, ns=(later, later))  # the calibration corrected since
    assert len(plan_batch([recordings[0]], out, calibration=cal).to_run) == 1


def test_a_corrupt_recording_is_reported_while_the_others_complete(recordings, client, tmp_path, capsys):
    folder = tmp_path / "archive"
    folder.mkdir()
    for rec in recordings[:2]:
        shutil.copy2(rec, folder / rec.name)
    (folder / "corrupt.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 5000)
    data = recordings[2].read_bytes()
    (folder / "truncated.h5").write_bytes(data[: len(data) // 2])
    code = main(["batch", str(folder), "--out", str(tmp_path / "out"), "--scheduler", client.scheduler.address])
    captured = capsys.readouterr()
    assert code == 1
    rows = {os.path.basename(r["recording"]): r for r in json.loads((tmp_path / "out" / "summary.json").read_text())}
    assert [rows[n]["status"] for n in sorted(rows)] == ["failed", "tracked", "tracked", "failed"]
    for name in ("corrupt.h5", "truncated.h5"):
        assert name in rows[name]["error"] and rows[name]["frames_tracked"] == 0, rows[name]
        assert f"failed: {folder / name}" in captured.err
        assert not (tmp_path / "out" / name).exists()
    assert "tracked 2, skipped 0 up to date, failed 2 of 4 recordings" in captured.out
    assert _partials(tmp_path / "out") == []


def test_a_worker_killed_in_a_task_gets_the_task_retried_and_the_batch_completes(first_batch, recordings, client,
                                                                                  tmp_path):
    out = tmp_path / "out"
    plan = plan_batch([recordings[0].parent], out)
    pids = {pid: address for address, pid in client.run(os.getpid).items()}
    done = {}
    batch = threading.Thread(target=lambda: done.setdefault("report", run_batch(plan, client=client, poll_s=0.05)))
    batch.start()
    killed = None
    deadline = time.monotonic() + 300
    while killed is None and batch.is_alive() and time.monotonic() < deadline:
        for name in _partials(out, tasks_only=True):  # .NAME.HOST-PID.partial: a task has begun writing NAME
            pid = int(name.rsplit(".", 2)[-2].rsplit("-", 1)[-1])
            if pid in pids:
                os.kill(pid, signal.SIGKILL)
                killed = (name.split(".")[1] + ".h5", pids[pid])
                break
        time.sleep(0.02)
    batch.join(600)
    assert killed is not None, "no task was seen running"
    report = done["report"]
    assert report.ok and report.count("tracked") == N_RECORDINGS
    retried = next(s for s in report.summaries if os.path.basename(s.results) == killed[0])
    assert retried.worker != killed[1]  # ran again on another worker (or the nanny's new process)
    assert _partials(out) == []
    first_out, _, _ = first_batch
    for s in report.summaries:  # the same meshes as the batch that was never disturbed
        np.testing.assert_array_equal(load_results(s.results).vertices,
                                      load_results(first_out / os.path.basename(s.results)).vertices)
    client.wait_for_workers(2, timeout=120)


def test_the_service_re_tracks_sessions_as_one_batch(first_batch, recordings, tmp_path):
    """POST /api/sessions/{name}/batch on the real controller: the sessions' recordings re-tracked on a local
    cluster of its own, into their results; the progress in the status; a second batch skips them.
    (Here rather than under tests/rig/service: it shares this module's recordings.)"""
    import httpx

    from rig.service.pipeline_controller import PipelineController
    from tests.rig.service.conftest import LiveServer, wait_for

    data = tmp_path / "data"
    with LiveServer(data, controller=PipelineController(clock="simulated")) as live, \
            httpx.Client(base_url=live.url, timeout=30) as c:
        for name in ("take-1", "take-2"):
            assert c.post("/api/sessions", json={"name": name}).status_code == 201
    for name, rec in (("take-1", recordings[0]), ("take-2", recordings[1])):
        shutil.copy2(rec, data / "sessions" / name / "recording.h5")
    with LiveServer(data, controller=PipelineController(clock="simulated")) as live, \
            httpx.Client(base_url=live.url, timeout=30) as c:
        r = c.post("/api/sessions/take-1/batch", json={"sessions": ["take-1", "take-2"], "workers": 2})
        assert r.status_code == 200, r.text
        assert r.json()["state"] == "batch"
        seen = []
        session = wait_for(lambda: (seen.append(c.get("/api/sessions/take-1/status").json()) or
                                    (s := c.get("/api/sessions/take-1").json())["state"] != "batch") and s,
                           timeout_s=600, what="the batch")
        assert session["state"] == "completed", session
        status = c.get("/api/sessions/take-1/status").json()
        assert (status["batch_recordings"], status["batch_done"], status["batch_failed"]) == (2, 2, 0)
        assert status["tracked"] == 2 * N_SETS and status["running"] is False
        assert all(s["batch_recordings"] == 2 for s in seen if s["running"])
        for name, rec in (("take-1", recordings[0]), ("take-2", recordings[1])):
            info = c.get(f"/api/sessions/{name}").json()["results"]
            assert info["n_frames"] == N_SETS and info["complete"] is True
            np.testing.assert_array_equal(load_results(data / "sessions" / name / "results.h5").vertices,
                                          load_results(first_batch[0] / rec.name).vertices)
            markers = c.get(f"/api/sessions/{name}/results/markers.json")  # as after a replay: the skin markers
            assert markers.status_code == 200, markers.text
        rows = json.loads((data / "sessions" / "take-1" / "batch" / "summary.json").read_text())
        assert [r["status"] for r in rows] == ["tracked", "tracked"]
        assert c.post("/api/sessions/take-1/batch", json={"sessions": ["take-1", "take-2"]}).status_code == 200
        wait_for(lambda: c.get("/api/sessions/take-1").json()["state"] == "completed", timeout_s=120,
                 what="the second batch")
        assert c.get("/api/sessions/take-1/status").json()["batch_skipped"] == 2
