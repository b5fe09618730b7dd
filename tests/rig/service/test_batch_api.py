"""``POST /api/sessions/{name}/batch`` with the fake controller: the job it makes, its refusals, its progress."""

from __future__ import annotations

from rig.service.controller import JobKind
from tests.rig.service.conftest import wait_for


def _recorded(client, name: str) -> None:
    assert client.post("/api/sessions", json={"name": name}).status_code == 201
    assert client.post(f"/api/sessions/{name}/recording/start", json={"duration_s": 0.2}).status_code == 200
    wait_for(lambda: client.get(f"/api/sessions/{name}").json()["state"] == "completed", what=f"{name}'s recording")


def test_a_batch_re_tracks_the_sessions_recordings_into_their_results(client, live):
    _recorded(client, "day1-a")
    _recorded(client, "day1-b")
    r = client.post("/api/sessions/day1-a/batch", json={"sessions": ["day1-a", "day1-b"], "workers": 2})
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "batch"
    run = r.json()["runs"][-1]
    assert run["kind"] == "batch" and run["sessions"] == ["day1-a", "day1-b"]
    job = live.controller.jobs[-1]
    assert job.kind is JobKind.batch and job.workers == 2 and job.overwrite is False
    data = live.app.state.settings.data_dir / "sessions"
    assert job.batch == ((data / "day1-a" / "recording.h5", data / "day1-a" / "results.h5"),
                         (data / "day1-b" / "recording.h5", data / "day1-b" / "results.h5"))
    session = wait_for(lambda: (s := client.get("/api/sessions/day1-a").json())["state"] == "completed" and s,
                       what="the batch")
    assert session["runs"][-1]["outcome"] == "completed"
    status = client.get("/api/sessions/day1-a/status").json()
    assert status["batch_recordings"] == 2 and status["batch_done"] == 2 and status["running"] is False


def test_a_batch_of_this_session_alone_is_the_default(client, live):
    _recorded(client, "solo")
    assert client.post("/api/sessions/solo/batch").status_code == 200
    wait_for(lambda: client.get("/api/sessions/solo").json()["state"] == "completed", what="the batch")
    assert [len(j.batch) for j in live.controller.jobs if j.kind is JobKind.batch] == [1]


def test_a_batch_that_cant_run_is_refused_naming_why(client):
    assert client.post("/api/sessions", json={"name": "empty"}).status_code == 201
    r = client.post("/api/sessions/empty/batch", json={})
    assert r.status_code == 409 and "'empty': has no recording to re-track" in r.json()["detail"]
    r = client.post("/api/sessions/empty/batch", json={"sessions": ["nobody"]})
    assert r.status_code == 404 and "nobody" in r.json()["detail"]
    r = client.post("/api/sessions/empty/batch", json={"sessions": ["empty", "empty"]})
    assert r.status_code == 422 and "each session once" in r.text
    r = client.post("/api/sessions/empty/batch", json={"sessions": []})
    assert r.status_code == 422
    r = client.post("/api/sessions/empty/batch", json={"workers": 0})
    assert r.status_code == 422
    r = client.post("/api/sessions/nobody/batch", json={})
    assert r.status_code == 404


def test_one_run_at_a_time_a_batch_included(client):
    _recorded(client, "busy")
    assert client.post("/api/sessions/busy/tracking/start", json={"record": False}).status_code == 200
    r = client.post("/api/sessions/busy/batch", json={})
    assert r.status_code == 409 and "busy" in r.json()["detail"]
    assert client.post("/api/sessions/busy/stop").status_code == 200
