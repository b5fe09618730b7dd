"""``PUT/GET /api/sessions/{name}/landmarks``: a session's first-frame landmarks, validated, stored in its folder,
and taken by its tracking or replay run (issue 16, interactive correction and bad input)."""

from __future__ import annotations

import json

import httpx
import pytest

from tests.rig.service.conftest import LiveServer, recorded_session, wait_for

#: six landmarks near a face 720 mm from the camera: nose tip, eye corners, mouth corners, chin
GIVEN = {"31": [1.5, -2.0, 712.4], "37": [-33.0, -38.5, 742.0], "46": [31.8, -38.9, 741.2],
         "49": [-22.1, 28.0, 731.6], "55": [23.4, 27.6, 730.9], "9": [0.8, 68.3, 738.2]}
IBUG_ORDER = ["9", "31", "37", "46", "49", "55"]


def _put(client, name: str, landmarks=GIVEN, **extra) -> httpx.Response:
    return client.put(f"/api/sessions/{name}/landmarks", json={"landmarks": landmarks, **extra})


def _put_raw(client, name: str, text: str) -> httpx.Response:
    return client.put(f"/api/sessions/{name}/landmarks", content=text, headers={"Content-Type": "application/json"})


def test_landmarks_put_are_got_back_and_listed_with_the_session(client, live, tmp_path):
    client.post("/api/sessions", json={"name": "s"})
    r = client.get("/api/sessions/s/landmarks")
    assert r.status_code == 404 and "has no landmarks" in r.json()["detail"]
    assert client.get("/api/sessions/s").json()["landmarks"] is None

    r = _put(client, "s", sigma_mm=1.5)
    assert r.status_code == 200, r.text
    stored = r.json()
    assert stored["landmarks"] == GIVEN and list(stored["landmarks"]) == IBUG_ORDER
    assert stored["sigma_mm"] == 1.5 and stored["source"] == "given" and stored["updated"] > 0
    assert client.get("/api/sessions/s/landmarks").json() == stored
    listed = client.get("/api/sessions/s").json()["landmarks"]
    on_disk = tmp_path / "data" / "sessions" / "s" / "landmarks.json"
    assert listed["name"] == "landmarks.json" and listed["size_bytes"] == on_disk.stat().st_size
    data = json.loads(on_disk.read_text())
    assert data["format"] == "facetrack-landmarks" and data["format_version"] == 1
    assert data["landmarks"] == GIVEN and data["sigma_mm"] == 1.5
    assert not [p.name for p in on_disk.parent.iterdir() if p.name.endswith(".tmp")]

    # a second PUT replaces them; sigma left out is the tracker's default (null)
    moved = {**GIVEN, "31": [2.0, -1.0, 711.0], "34": [1.0, 8.0, 718.5]}
    again = _put(client, "s", moved).json()
    assert again["landmarks"] == moved and again["sigma_mm"] is None
    assert client.get("/api/sessions/s/landmarks").json() == again


NAN_TEXT = '{"landmarks": {"31": [NaN, -2.0, 712.4], "37": [-33, -38.5, 742], "46": [31.8, -38.9, 741.2], ' \
           '"49": [-22.1, 28, 731.6], "55": [23.4, 27.6, 730.9], "9": [0.8, 68.3, 738.2]}}'

BAD = [  # (what, raw JSON text of the body, the field named, words of the message)
    ("NaN", NAN_TEXT, ["landmarks", "31", 0], "finite number"),
    ("Infinity", NAN_TEXT.replace("NaN", "Infinity"), ["landmarks", "31", 0], "finite number"),
    ("-Infinity", NAN_TEXT.replace("NaN", "-Infinity"), ["landmarks", "31", 0], "finite number"),
    ("number 0", json.dumps({"landmarks": {**GIVEN, "0": [1, 2, 3]}}), ["landmarks", "0", "[key]"], "1..68"),
    ("number 69", json.dumps({"landmarks": {**GIVEN, "69": [1, 2, 3]}}), ["landmarks", "69", "[key]"], "1..68"),
    ("number 99", json.dumps({"landmarks": {**GIVEN, "99": [1, 2, 3]}}), ["landmarks", "99", "[key]"], "1..68"),
    ("leading zero", json.dumps({"landmarks": {**GIVEN, "031": [1, 2, 3]}}), ["landmarks", "031", "[key]"], "1..68"),
    ("not a number", json.dumps({"landmarks": {**GIVEN, "31": ["nose", -2.0, 712.4]}}), ["landmarks", "31", 0],
     "valid number"),
    ("a number in a string", json.dumps({"landmarks": {**GIVEN, "31": ["1.5", -2.0, 712.4]}}),
     ["landmarks", "31", 0], "valid number"),
    ("2 coordinates", json.dumps({"landmarks": {**GIVEN, "31": [1.5, -2.0]}}), ["landmarks", "31", 2], "required"),
    ("4 coordinates", json.dumps({"landmarks": {**GIVEN, "31": [1.5, -2.0, 712.4, 1.0]}}), ["landmarks", "31"],
     "at most 3"),
    ("5 landmarks", json.dumps({"landmarks": {k: GIVEN[k] for k in IBUG_ORDER[:5]}}), ["landmarks"],
     "at least 6 landmarks"),
    ("sigma 0", json.dumps({"landmarks": GIVEN, "sigma_mm": 0}), ["sigma_mm"], "greater than 0"),
    ("sigma Infinity", '{"landmarks": %s, "sigma_mm": Infinity}' % json.dumps(GIVEN), ["sigma_mm"], "finite number"),
    ("an unknown field", json.dumps({"landmarks": GIVEN, "colour": "red"}), ["colour"], "not permitted"),
]


@pytest.mark.parametrize("what, text, loc, words", BAD, ids=[b[0] for b in BAD])
def test_bad_landmarks_get_422_naming_the_field_and_change_nothing(client, what, text, loc, words):
    client.post("/api/sessions", json={"name": "s"})
    before = _put(client, "s").json()
    session = client.get("/api/sessions/s").json()
    r = _put_raw(client, "s", text)
    assert r.status_code == 422, r.text
    [detail] = r.json()["detail"]
    assert detail["loc"] == ["body", *loc] and words in detail["msg"], detail
    assert "input" not in detail and "nose" not in r.text  # the input is not echoed
    assert client.get("/api/sessions/s/landmarks").json() == before
    assert client.get("/api/sessions/s").json() == session


def test_a_body_over_the_service_s_limit_is_413_and_changes_nothing(client):
    client.post("/api/sessions", json={"name": "s"})
    before = _put(client, "s").json()
    padded = json.dumps({"landmarks": GIVEN, "note": " " * (64 * 1024)})
    r = _put_raw(client, "s", padded)
    assert r.status_code == 413 and "at most 65536 bytes" in r.json()["detail"]
    assert client.get("/api/sessions/s/landmarks").json() == before


def test_a_put_on_a_finished_session_or_a_running_one_is_409_and_disturbs_nothing(client, live):
    recorded_session(client, "done")
    r = _put(client, "done")
    assert r.status_code == 409 and "its run has ended (state completed)" in r.json()["detail"]
    assert client.get("/api/sessions/done/landmarks").status_code == 404

    client.post("/api/sessions", json={"name": "tracked"})
    client.post("/api/sessions/tracked/tracking/start", json={})
    wait_for(lambda: client.get("/api/sessions/tracked/status").json()["tracked"] >= 2, what="2 tracked frames")
    jobs, frames = len(live.controller.jobs), client.get("/api/sessions/tracked/status").json()["frames"]
    r = _put(client, "tracked")
    assert r.status_code == 409 and "is tracking" in r.json()["detail"], r.text
    # the run goes on as it started
    wait_for(lambda: client.get("/api/sessions/tracked/status").json()["frames"] > frames, what="more frames")
    assert len(live.controller.jobs) == jobs and live.controller.jobs[-1].landmarks is None
    assert client.get("/api/sessions/tracked").json()["state"] == "tracking"
    wait_for(lambda: client.post("/api/sessions/tracked/stop").status_code == 200, what="the run's end")
    r = _put(client, "tracked")
    assert r.status_code == 409 and "has tracked results already" in r.json()["detail"]
    assert client.get("/api/sessions/tracked/landmarks").status_code == 404


def test_an_unknown_session_has_no_landmarks_to_put_or_get(client):
    r = _put(client, "nobody")
    assert r.status_code == 404 and "'nobody': no such session" in r.json()["detail"]
    assert client.get("/api/sessions/nobody/landmarks").status_code == 404
    assert client.get("/api/sessions").json()["sessions"] == []


def test_stored_landmarks_survive_a_restart_of_the_service(tmp_path):
    with LiveServer(tmp_path / "data") as live, httpx.Client(base_url=live.url, timeout=10) as c:
        c.post("/api/sessions", json={"name": "s"})
        stored = _put(c, "s", sigma_mm=2.5).json()
    with LiveServer(tmp_path / "data") as live, httpx.Client(base_url=live.url, timeout=10) as c:
        assert c.get("/api/sessions/s/landmarks").json() == stored
        assert c.get("/api/sessions/s").json()["landmarks"]["name"] == "landmarks.json"
        c.post("/api/sessions/s/tracking/start", json={"duration_s": 0.2})
        assert live.controller.jobs[-1].landmarks[31] == GIVEN["31"]


EXPECTED_JOB_LANDMARKS = {int(k): v for k, v in GIVEN.items()}


def test_tracking_and_replay_runs_start_from_the_sessions_landmarks(client, live):
    client.post("/api/sessions", json={"name": "live"})
    _put(client, "live", sigma_mm=1.0)
    assert client.post("/api/sessions/live/tracking/start", json={}).status_code == 200
    job = live.controller.jobs[-1]
    assert job.kind.value == "track" and job.landmarks == EXPECTED_JOB_LANDMARKS and job.landmark_sigma_mm == 1.0
    wait_for(lambda: client.post("/api/sessions/live/stop").status_code == 200, what="the tracking run's end")

    recorded_session(client, "rec")
    assert live.controller.jobs[-1].landmarks is None  # a recording run tracks nothing
    client.post("/api/sessions", json={"name": "again"})
    _put(client, "again")
    assert client.post("/api/sessions/again/replay", json={"source": "rec"}).status_code == 200
    job = live.controller.jobs[-1]
    assert job.kind.value == "replay" and job.landmarks == EXPECTED_JOB_LANDMARKS and job.landmark_sigma_mm is None
    wait_for(lambda: client.get("/api/sessions/again").json()["state"] == "completed", what="the replay")

    # without landmarks of its own, a replay gets none (the controller finds the face, or the subject's)
    assert client.post("/api/sessions/rec/replay", json={}).status_code == 200
    assert live.controller.jobs[-1].landmarks is None


def test_a_damaged_landmarks_file_refuses_the_run_rather_than_tracking_without_it(client, live, tmp_path):
    client.post("/api/sessions", json={"name": "s"})
    _put(client, "s")
    path = tmp_path / "data" / "sessions" / "s" / "landmarks.json"
    path.write_text(path.read_text()[:40])
    jobs = len(live.controller.jobs)
    r = client.post("/api/sessions/s/tracking/start", json={})
    assert r.status_code == 409 and "'s': its landmarks.json can't be read" in r.json()["detail"], r.text
    assert len(live.controller.jobs) == jobs and client.get("/api/sessions/s").json()["state"] == "created"
    assert client.get("/api/sessions/s/landmarks").status_code == 409


class _Pipeline:
    """Stands in for rig.pipeline.Pipeline: records what it was built with, runs until stopped."""

    built: list[dict] = []

    def __init__(self, source, **kwargs):
        import threading

        from rig.pipeline.modes import SourceMode

        _Pipeline.built.append({"source": source, **kwargs})
        self._ended = threading.Event()
        self._source = SourceMode.simulated
        self.state = "running"

    def add_listener(self, fn) -> None:
        pass

    def start(self) -> None:
        pass

    def stop(self) -> None:
        self.state = "finished"
        self._ended.set()

    def wait(self, timeout=None) -> bool:
        return self._ended.wait(timeout)

    def status(self):
        from rig.pipeline.status import PipelineStatus

        return PipelineStatus(state=self.state, error=None, source=self._source)


def test_the_pipeline_tracks_from_the_put_landmarks_not_the_serve_ones_nor_the_subjects(tmp_path, monkeypatch):
    pytest.importorskip("rig.pipeline")
    import rig.pipeline

    from rig.service.pipeline_controller import PipelineController

    monkeypatch.setattr(rig.pipeline, "Pipeline", _Pipeline)
    _Pipeline.built.clear()
    serve_landmarks = {k: [0.0, 0.0, 600.0 + k] for k in (31, 37, 46, 49, 55, 9)}  # rig serve --landmarks
    controller = PipelineController(clock="simulated", n_sets=2, landmarks=serve_landmarks)
    with LiveServer(tmp_path / "data", controller=controller) as live, \
            httpx.Client(base_url=live.url, timeout=10) as c:
        for name, given in (("given", True), ("plain", False)):
            c.post("/api/sessions", json={"name": name})
            if given:
                _put(c, name, sigma_mm=0.8)
            assert c.post(f"/api/sessions/{name}/tracking/start", json={}).status_code == 200
            wait_for(lambda: c.post(f"/api/sessions/{name}/stop").status_code == 200, what="the run's end")
    given_run, plain_run = _Pipeline.built
    assert given_run["landmarks"] == EXPECTED_JOB_LANDMARKS and given_run["landmark_sigma_mm"] == 0.8
    assert plain_run["landmarks"] == serve_landmarks  # without a PUT: rig serve --landmarks, as before
    assert plain_run["landmark_sigma_mm"] is None
