"""Sessions survive the service: a killed service's running session comes back interrupted; the disk is the truth."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import httpx
import numpy as np
import pytest

from rig.service.app import create_app
from rig.service.errors import ServiceError
from tests.rig.service.conftest import LiveServer, wait_for
from tests.rig.service.fakes import FakeController, surface

ROOT = Path(__file__).resolve().parents[3]

#: the process groups of the services started here (each in a session of its own)
_GROUPS: list[int] = []


@pytest.fixture(autouse=True)
def _reap_orphans():
    """After each test, kill what a killed service left running (its pipeline's source and worker live
    on as orphans: nothing stops them), so that they don't load the machine for the tests after."""
    yield
    while _GROUPS:
        try:
            os.killpg(_GROUPS.pop(), signal.SIGKILL)
        except ProcessLookupError:
            pass


class ServiceProcess:
    """The service with the fake controller in a child process on 127.0.0.1."""

    def __init__(self, data_dir: Path, tmp: Path, pipeline: bool = False):
        self.port_file = tmp / f"port-{time.monotonic_ns()}"
        self.proc = subprocess.Popen([sys.executable, "-m", "tests.rig.service.serve_fake", str(data_dir),
                                      str(self.port_file), *(["--pipeline"] if pipeline else [])], cwd=ROOT,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
        _GROUPS.append(self.proc.pid)
        port = wait_for(lambda: self.port_file.is_file() and self.port_file.read_text(), timeout_s=30,
                        what="the service process to listen")
        self.client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10)
        wait_for(self._up, timeout_s=30, what="the service to answer")

    def _up(self) -> bool:
        if self.proc.poll() is not None:
            raise AssertionError(f"the service exited: {self.proc.stdout.read().decode()}")
        try:
            return self.client.get("/api/health").status_code == 200
        except httpx.TransportError:
            return False

    def kill(self, sig=signal.SIGKILL) -> int:
        self.client.close()
        self.proc.send_signal(sig)
        code = self.proc.wait(30)
        self.proc.stdout.close()
        return code


def test_killed_service_leaves_its_running_session_interrupted(tmp_path):
    data = tmp_path / "data"
    first = ServiceProcess(data, tmp_path)
    try:
        c = first.client
        c.post("/api/sessions", json={"name": "done"})
        c.post("/api/sessions/done/recording/start", json={})
        wait_for(lambda: c.get("/api/sessions/done/status").json()["recorded_frames"] >= 5, what="5 frames")
        assert c.post("/api/sessions/done/recording/stop").json()["state"] == "completed"
        c.post("/api/sessions", json={"name": "live"})
        assert c.post("/api/sessions/live/tracking/start", json={}).json()["state"] == "tracking"
        wait_for(lambda: c.get("/api/sessions/live/status").json()["tracked"] >= 8, what="8 tracked frames")
    finally:
        assert first.kill() == -signal.SIGKILL

    second = ServiceProcess(data, tmp_path)
    try:
        sessions = {s["name"]: s for s in second.client.get("/api/sessions").json()["sessions"]}
        assert set(sessions) == {"done", "live"}
        assert sessions["done"]["state"] == "completed" and sessions["done"]["recording"]["complete"] is True
        live = sessions["live"]
        assert live["state"] == "interrupted"
        assert "interrupted" in live["error"] and "tracking" in live["error"]
        assert live["runs"][-1]["kind"] == "track" and live["runs"][-1]["outcome"] == "interrupted"
        assert live["runs"][-1]["ended"] is not None
        # What was flushed before the kill is there, and says it was never closed.
        assert live["results"]["n_frames"] >= 8 and live["results"]["complete"] is False
        assert live["recording"]["n_frames"] >= 8 and live["recording"]["complete"] is False
        status = second.client.get("/api/sessions/live/status").json()
        assert status["state"] == "interrupted" and status["running"] is False and "interrupted" in status["error"]
        # The interrupted session's results still download, frame by frame as tracked.
        r = second.client.get("/api/sessions/live/results/markers.json")
        assert r.status_code == 200 and len(r.json()["frame_index"]) == live["results"]["n_frames"]
        # And a new run can start.
        second.client.post("/api/sessions", json={"name": "again"})
        assert second.client.post("/api/sessions/again/replay", json={"source": "done"}).status_code == 200
    finally:
        second.kill(signal.SIGTERM)


def _flushed_frames(path: Path) -> int:
    """Frames a results file being written holds (its flushed blocks), read as another process would."""
    try:
        with h5py.File(path, "r", swmr=True, locking=False) as f:
            return int(f["frame_index"].shape[0])
    except (OSError, KeyError, ValueError):
        return 0


@pytest.mark.slow
def test_a_service_killed_while_tracking_leaves_results_that_open_with_every_flushed_frame(tmp_path):
    from rig.cli import main as rig
    from rig.pipeline import load_results

    data = tmp_path / "data"
    folder = data / "sessions" / "live"
    first = ServiceProcess(data, tmp_path, pipeline=True)
    try:
        c = first.client
        c.post("/api/sessions", json={"name": "live"})
        assert c.post("/api/sessions/live/tracking/start", json={}).status_code == 200
        # what the file holds was flushed: once it holds a few frames, kill the service at once
        results = folder / "results.h5"
        flushed = wait_for(lambda: _flushed_frames(results) >= 3 and _flushed_frames(results), timeout_s=240,
                           what="3 flushed frames")
    finally:
        assert first.kill() == -signal.SIGKILL
    kept = load_results(folder / "results.h5")
    assert not kept.complete and kept.frame_index.size >= flushed
    assert kept.frame_index.tolist() == list(range(kept.frame_index.size))
    assert np.isfinite(kept.vertices[kept.scan_ok]).all() and kept.faces.shape[0] > 0

    # The restarted service lists what the file holds.
    second = ServiceProcess(data, tmp_path)
    try:
        live = second.client.get("/api/sessions/live").json()
        assert live["state"] == "interrupted" and "replay" in live["error"]
        assert live["results"] == {"name": "results.h5", "size_bytes": (folder / "results.h5").stat().st_size,
                                   "n_frames": kept.frame_index.size, "complete": False}
    finally:
        second.kill(signal.SIGTERM)

    # rig replay of the session's recording rebuilds the rest: the same meshes for the frames kept, and more.
    rebuilt_path = tmp_path / "rebuilt.h5"
    assert rig(["replay", str(folder / "recording.h5"), "--results", str(rebuilt_path)]) == 0
    rebuilt = load_results(rebuilt_path)
    n = kept.frame_index.size
    assert rebuilt.complete and rebuilt.frame_index.size >= n
    np.testing.assert_allclose(rebuilt.vertices[:n], kept.vertices, atol=0.05)


def test_stopping_the_service_ends_the_run_cleanly(tmp_path):
    data = tmp_path / "data"
    proc = ServiceProcess(data, tmp_path)
    c = proc.client
    c.post("/api/sessions", json={"name": "s"})
    c.post("/api/sessions/s/tracking/start", json={})
    wait_for(lambda: c.get("/api/sessions/s/status").json()["tracked"] >= 3, what="3 tracked frames")
    # uvicorn shuts down gracefully, then re-raises the signal it caught: exit status -SIGTERM.
    assert proc.kill(signal.SIGTERM) in (0, -signal.SIGTERM)
    with h5py.File(data / "sessions" / "s" / "results.h5", "r") as f:
        assert f.attrs["complete"]
        n = f["vertices"].shape[0]
        assert (f["vertices"][n - 1] == surface(n - 1)).all()
    record = json.loads((data / "sessions" / "s" / "session.json").read_text())
    assert record["state"] == "completed" and record["runs"][-1]["outcome"] == "stopped"


def test_the_index_is_rebuilt_from_the_session_folders(tmp_path):
    data = tmp_path / "data"
    with LiveServer(data) as live, httpx.Client(base_url=live.url, timeout=10) as c:
        for name in ("a", "b", "c"):
            assert c.post("/api/sessions", json={"name": name, "description": f"take {name}"}).status_code == 201
        c.post("/api/sessions/b/recording/start", json={"duration_s": 0.3})
        wait_for(lambda: c.get("/api/sessions/b").json()["state"] == "completed", what="the timed recording")
        n_b = c.get("/api/sessions/b").json()["recording"]["n_frames"]
        assert n_b >= 3
    # Files are the truth: a session folder removed, another copied in, the index deleted.
    shutil.rmtree(data / "sessions" / "a")
    shutil.copytree(data / "sessions" / "c", data / "sessions" / "d")
    record = json.loads((data / "sessions" / "d" / "session.json").read_text())
    (data / "sessions" / "d" / "session.json").write_text(json.dumps({**record, "name": "d"}))
    os.unlink(data / "index.sqlite")
    (data / "sessions" / "e").mkdir()  # a folder without its record: kept, and marked
    (data / "sessions" / "not a session").mkdir()  # not a session name: ignored
    with LiveServer(data) as live, httpx.Client(base_url=live.url, timeout=10) as c:
        sessions = {s["name"]: s for s in c.get("/api/sessions").json()["sessions"]}
        assert set(sessions) == {"b", "c", "d", "e"}
        assert sessions["b"]["recording"]["n_frames"] == n_b and sessions["b"]["description"] == "take b"
        assert sessions["d"]["description"] == "take c"
        assert sessions["e"]["state"] == "interrupted" and "session.json" in sessions["e"]["error"]


def test_one_service_per_data_folder(tmp_path):
    with LiveServer(tmp_path / "data"):
        with pytest.raises(ServiceError, match="in use by another service"):
            create_app(tmp_path / "data", controller=FakeController())


def test_unusable_data_folder_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(ServiceError, match=r"data_dir .*file/data: can't create it"):
        create_app(blocker / "data", controller=FakeController())
    with pytest.raises(ServiceError, match=r"data_dir /proc/facetrack: can't create it"):
        create_app("/proc/facetrack", controller=FakeController())
    if os.geteuid() != 0:  # root writes anywhere: the permission case only holds for other users
        ro = tmp_path / "ro"
        (ro / "sessions").mkdir(parents=True)
        ro.chmod(0o500)
        (ro / "sessions").chmod(0o500)
        try:
            with pytest.raises(ServiceError, match="not writable"):
                create_app(ro, controller=FakeController())
        finally:
            (ro / "sessions").chmod(0o700)
            ro.chmod(0o700)


def test_the_serve_command_reports_an_unusable_data_folder(tmp_path, capsys):
    from rig.cli import main

    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["serve", "--data-dir", str(blocker / "d"), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rig serve: data_dir ") and "can't create it" in err


def test_a_data_folder_that_stops_taking_writes_gives_507(tmp_path):
    data = tmp_path / "data"
    with LiveServer(data) as live, httpx.Client(base_url=live.url, timeout=10) as c:
        assert c.post("/api/sessions", json={"name": "ok"}).status_code == 201
        # The disk goes away under the service (here: its sessions folder is replaced by a file).
        (data / "sessions").rename(data / "moved")
        (data / "sessions").write_text("in the way")
        r = c.post("/api/sessions", json={"name": "later"})
        assert r.status_code == 507
        assert "session 'later': can't create its folder" in r.json()["detail"]
        (data / "sessions").unlink()
        (data / "moved").rename(data / "sessions")
        assert c.post("/api/sessions", json={"name": "later"}).status_code == 201


def test_rig_serve_command_runs_the_service(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "serve", "--port", "0", "--data-dir",
                             str(tmp_path / "d"), "--log-level", "warning"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("rig serve: data in "), line
        url = line.split("dashboard ")[1].split("/,")[0]
        assert url.startswith("http://127.0.0.1:")
        h = httpx.get(url + "/api/health", timeout=10).json()
        assert h["ok"] and h["controller"].startswith("pipeline (simulated rig") and not h["token_required"]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        proc.stdout.close()
