"""Starting and stopping runs: a stop answers at once and the run ends in the background; the status agrees
with the session's state."""

from __future__ import annotations

import threading
import time

import httpx

from rig.service.controller import RunStatus
from tests.rig.service.conftest import LiveServer, recorded_session, wait_for
from tests.rig.service.fakes import FakeController, FakeRun


def test_a_stop_answers_at_once_and_the_run_ends_in_the_background(tmp_path):
    # A live run drains what it captured before it ends (seconds); here it drains until the test lets it end.
    controller = FakeController(slow_stop=True)
    with LiveServer(tmp_path / "data", controller=controller) as live, \
            httpx.Client(base_url=live.url, timeout=10) as c:
        c.post("/api/sessions", json={"name": "s"})
        assert c.post("/api/sessions/s/tracking/start", json={}).status_code == 200
        t0 = time.monotonic()
        r = c.post("/api/sessions/s/tracking/stop")  # right after the start
        took = time.monotonic() - t0
        assert r.status_code == 202, r.text
        assert r.json()["state"] == "stopping" and r.json()["runs"][-1]["outcome"] is None
        assert took < 5.0, f"the stop took {took:.1f} s"  # it waits 0.5 s for the run's end, no longer
        status = c.get("/api/sessions/s/status").json()
        assert status["state"] == "stopping" and status["running"] is True
        # Asked again, the answer is the same; nothing else starts while it ends.
        assert c.post("/api/sessions/s/stop").status_code == 202
        assert c.post("/api/sessions/s/tracking/start", json={}).status_code == 409
        controller.finish_stops()
        session = wait_for(lambda: (s := c.get("/api/sessions/s").json())["state"] == "completed" and s,
                           what="the run's end")
        assert session["runs"][-1]["outcome"] == "stopped" and session["results"]["complete"] is True
        assert c.get("/api/sessions/s/status").json()["running"] is False


def test_a_stop_of_a_run_that_ends_at_once_answers_with_its_end(client):
    client.post("/api/sessions", json={"name": "quick"})
    client.post("/api/sessions/quick/recording/start", json={})
    r = client.post("/api/sessions/quick/recording/stop")
    assert r.status_code == 200 and r.json()["state"] == "completed" and r.json()["recording"]["complete"] is True


def test_many_stops_at_once_leave_the_service_answering(tmp_path):
    controller = FakeController(slow_stop=True)
    with LiveServer(tmp_path / "data", controller=controller) as live, \
            httpx.Client(base_url=live.url, timeout=10) as c:
        c.post("/api/sessions", json={"name": "s"})
        assert c.post("/api/sessions/s/tracking/start", json={}).status_code == 200
        codes: list = []

        def stop():
            with httpx.Client(base_url=live.url, timeout=30) as own:
                try:
                    codes.append(own.post("/api/sessions/s/stop").status_code)
                except httpx.HTTPError as exc:
                    codes.append(repr(exc))

        threads = [threading.Thread(target=stop) for _ in range(60)]  # more than the server's worker threads
        for t in threads:
            t.start()
        t0 = time.monotonic()
        r = c.get("/api/sessions/s/status")  # while the stops wait for the run's end
        took = time.monotonic() - t0
        for t in threads:
            t.join(40)
        assert r.status_code == 200 and took < 5.0, f"a status GET took {took:.1f} s among 60 stops"
        assert codes == [202] * 60
        controller.finish_stops()
        wait_for(lambda: c.get("/api/sessions/s").json()["state"] == "completed", what="the run's end")


class _EndingRun(FakeRun):
    """A run in its last moments: its own figures say it no longer runs, its files are still being closed."""

    def status(self) -> RunStatus:
        return RunStatus(**{**super().status().as_dict(), "running": False})

    def done(self) -> bool:
        return False


class _EndingController(FakeController):
    def start(self, job, sink):
        run = _EndingRun(job, sink, self.rate_hz)
        self.runs.append(run)
        return run


def test_the_status_says_running_exactly_while_the_session_runs(tmp_path):
    controller = _EndingController()
    with LiveServer(tmp_path / "data", controller=controller) as live, \
            httpx.Client(base_url=live.url, timeout=10) as c:
        c.post("/api/sessions", json={"name": "s"})
        c.post("/api/sessions/s/tracking/start", json={})
        wait_for(lambda: c.get("/api/sessions/s/status").json()["tracked"] >= 2, what="2 tracked frames")
        status = c.get("/api/sessions/s/status").json()
        assert status["state"] == "tracking" and status["running"] is True
        controller.runs[0].stop()
        controller.runs[0].wait(10)
        controller.runs[0].done = lambda: True  # the monitor records the end now
        wait_for(lambda: c.get("/api/sessions/s").json()["state"] == "completed", what="the run's end")
        status = c.get("/api/sessions/s/status").json()
        assert status["state"] == "completed" and status["running"] is False


def test_a_replay_of_an_unreadable_recording_is_refused_naming_it_and_leaves_nothing(client, live, tmp_path):
    recorded_session(client, "rec")
    path = tmp_path / "data" / "sessions" / "rec" / "recording.h5"
    path.write_bytes(b"\0" * 4096 + path.read_bytes()[4096:])  # its header overwritten
    client.post("/api/sessions", json={"name": "again"})
    jobs = len(live.controller.jobs)
    for name, body, loc in (("again", {"source": "rec"}, ["body", "source"]), ("rec", {}, ["path", "name"])):
        before = client.get(f"/api/sessions/{name}").json()
        r = client.post(f"/api/sessions/{name}/replay", json=body)
        assert r.status_code == 422, r.text
        [detail] = r.json()["detail"]
        assert detail["loc"] == loc and detail["type"] == "recording_unreadable"
        assert "session 'rec': its recording.h5 can't be replayed" in detail["msg"]
        assert "not a readable HDF5 file" in detail["msg"]
        # nothing started, nothing written: the next replay isn't in the way of anything
        assert not (tmp_path / "data" / "sessions" / name / "results.h5").exists()
        assert client.get(f"/api/sessions/{name}").json() == before
    assert len(live.controller.jobs) == jobs


def test_results_that_hold_no_frame_are_not_in_the_way_of_the_next_replay(client, live, tmp_path):
    recorded_session(client, "rec")
    live.controller.fail_after = 0  # the replay fails before its first frame
    assert client.post("/api/sessions/rec/replay", json={}).status_code == 200
    failed = wait_for(lambda: (s := client.get("/api/sessions/rec").json())["state"] == "failed" and s,
                      what="the replay to fail")
    assert failed["results"]["n_frames"] == 0
    live.controller.fail_after = None
    assert client.post("/api/sessions/rec/replay", json={}).status_code == 200  # no overwrite needed
    done = wait_for(lambda: (s := client.get("/api/sessions/rec").json())["state"] == "completed" and s,
                    what="the replay")
    assert done["results"]["n_frames"] == done["recording"]["n_frames"]
