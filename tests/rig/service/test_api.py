"""The REST service on a real uvicorn server, driven by httpx: sessions, runs, status, downloads."""

from __future__ import annotations

import csv
import io
import json
import zipfile

import h5py
import numpy as np
import pytest

from tests.rig.service.conftest import wait_for
from tests.rig.service.fakes import (
    MARKER_NAMES,
    MARKER_OFFSET_MM,
    MARKER_VERTICES,
    PARAM_NAMES,
    camera_frame,
    faces,
    params,
    residual,
    surface,
)


def _obj(text: str):
    v = np.array([[float(x) for x in line.split()[1:4]] for line in text.splitlines() if line.startswith("v ")])
    f = np.array([[int(x) - 1 for x in line.split()[1:4]] for line in text.splitlines() if line.startswith("f ")])
    return v, f


def _ply(data: bytes):
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    n = int(next(line.split()[2] for line in header if line.startswith("element vertex")))
    nf = int(next(line.split()[2] for line in header if line.startswith("element face")))
    v = np.frombuffer(data[end:end + 12 * n], "<f4").reshape(n, 3)
    rec = np.frombuffer(data[end + 12 * n:], dtype=[("n", "u1"), ("i", "<i4", (3,))], count=nf)
    assert (rec["n"] == 3).all()
    return v, rec["i"]


def test_record_track_stop_download(client, live):
    # A session is created, listed and read back.
    r = client.post("/api/sessions", json={"name": "smile-01", "description": "first take"})
    assert r.status_code == 201, r.text
    assert r.json()["state"] == "created" and r.json()["description"] == "first take"
    assert [s["name"] for s in client.get("/api/sessions").json()["sessions"]] == ["smile-01"]

    # Record raw frames until at least 10 are written, then stop: the file is closed and listed.
    r = client.post("/api/sessions/smile-01/recording/start", json={})
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "recording"
    wait_for(lambda: client.get("/api/sessions/smile-01/status").json()["recorded_frames"] >= 10, what="10 frames")
    r = client.post("/api/sessions/smile-01/recording/stop")
    assert r.status_code == 200, r.text
    session = r.json()
    assert session["state"] == "completed"
    assert session["runs"][-1]["kind"] == "record" and session["runs"][-1]["outcome"] == "stopped"
    n_recorded = session["recording"]["n_frames"]
    assert n_recorded >= 10 and session["recording"]["complete"] is True
    assert session["results"] is None

    # The recording downloads whole: every frame as the camera gave it.
    r = client.get("/api/sessions/smile-01/recording.h5")
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-hdf5"
    with h5py.File(io.BytesIO(r.content), "r") as f:
        assert f["frames"].shape[0] == n_recorded
        for k in range(n_recorded):
            np.testing.assert_array_equal(f["frames"][k], camera_frame(k))

    # Live tracking on a second session; status carries the figures while it runs.
    assert client.post("/api/sessions", json={"name": "smile-02"}).status_code == 201
    r = client.post("/api/sessions/smile-02/tracking/start", json={"record": True})
    assert r.status_code == 200 and r.json()["state"] == "tracking"
    status = wait_for(lambda: (s := client.get("/api/sessions/smile-02/status").json())["tracked"] >= 12 and s,
                      what="12 tracked frames")
    assert status["running"] is True and status["state"] == "tracking"
    assert status["fps"] > 0 and status["latency_p50_ms"] == 12.0 and status["latency_p99_ms"] == 20.0
    assert status["residual_rms_mm"] == pytest.approx(residual(status["tracked"] - 1), abs=2e-3)
    # One run at a time: the rig has one camera.
    r = client.post("/api/sessions/smile-01/replay", json={})
    assert r.status_code == 409 and "busy" in r.json()["detail"] and "smile-02" in r.json()["detail"]
    r = client.get("/api/sessions/smile-02/results/parameters.json")
    assert r.status_code == 409 and "tracking" in r.json()["detail"]
    r = client.post("/api/sessions/smile-02/tracking/stop")
    assert r.status_code == 200, r.text
    session = r.json()
    assert session["state"] == "completed"
    n = session["results"]["n_frames"]
    assert n >= 12 and session["results"]["complete"] is True and session["recording"]["n_frames"] == n
    status = client.get("/api/sessions/smile-02/status").json()
    assert status["running"] is False and status["tracked"] == n  # the final figures stay

    # Results: the HDF5 itself.
    r = client.get("/api/sessions/smile-02/results/meshes.h5")
    assert r.status_code == 200
    with h5py.File(io.BytesIO(r.content), "r") as f:
        vertices = f["vertices"][()]
    assert vertices.shape == (n, 24 * 32, 3)
    for k in range(n):
        np.testing.assert_array_equal(vertices[k], surface(k))

    # OBJ and PLY zips: one mesh per frame, the same vertices (OBJ keeps 5 decimals) and triangles.
    for fmt in ("obj", "ply"):
        r = client.get(f"/api/sessions/smile-02/results/meshes_{fmt}.zip")
        assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
        with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
            names = sorted(zf.namelist())
            assert names == sorted([f"frame_{k:06d}.{fmt}" for k in range(n)] + ["manifest.json"])
            manifest = json.loads(zf.read("manifest.json"))
            assert [e["frame_index"] for e in manifest["frames"]] == list(range(n))
            for k in (0, n // 2, n - 1):
                data = zf.read(f"frame_{k:06d}.{fmt}")
                v, f = _obj(data.decode()) if fmt == "obj" else _ply(data)
                np.testing.assert_allclose(v, surface(k), atol=1e-5 if fmt == "obj" else 0)
                np.testing.assert_array_equal(f, faces())

    # Parameters, JSON and CSV.
    p = client.get("/api/sessions/smile-02/results/parameters.json").json()
    assert p["parameter_names"] == PARAM_NAMES and p["frame_index"] == list(range(n))
    np.testing.assert_allclose(p["parameters"], [params(k) for k in range(n)], rtol=1e-12)
    np.testing.assert_allclose(p["residual_rms_mm"], [residual(k) for k in range(n)], rtol=1e-12)
    r = client.get("/api/sessions/smile-02/results/parameters.csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.reader(io.StringIO(r.text)))
    assert rows[0] == ["frame_index", "time_s", "residual_rms_mm", "inlier_fraction", "failed", *PARAM_NAMES]
    assert len(rows) == n + 1
    for k in (0, n - 1):
        np.testing.assert_allclose([float(x) for x in rows[k + 1][5:]], params(k), rtol=1e-12)
        assert int(rows[k + 1][0]) == k and rows[k + 1][4] == "False"

    # Markers, JSON and CSV: positions on the tracked mesh and their error against the truth (0.5 mm).
    m = client.get("/api/sessions/smile-02/results/markers.json").json()
    assert m["marker_names"] == MARKER_NAMES
    np.testing.assert_allclose(m["positions"], [surface(k)[MARKER_VERTICES] for k in range(n)], atol=1e-4)
    np.testing.assert_allclose(m["error_mm"], np.full((n, 4), np.linalg.norm(MARKER_OFFSET_MM)), atol=1e-4)
    rows = list(csv.DictReader(io.StringIO(client.get("/api/sessions/smile-02/results/markers.csv").text)))
    assert len(rows) == 4 * n
    last = [r for r in rows if int(r["frame_index"]) == n - 1]
    np.testing.assert_allclose([[float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])] for r in last],
                               surface(n - 1)[MARKER_VERTICES], atol=1e-4)
    assert [r["marker"] for r in last] == MARKER_NAMES

    # Replay the first session's recording into a third: it ends by itself after every frame.
    assert client.post("/api/sessions", json={"name": "smile-03"}).status_code == 201
    r = client.post("/api/sessions/smile-03/replay", json={"source": "smile-01"})
    assert r.status_code == 200 and r.json()["state"] == "replaying"
    session = wait_for(lambda: (s := client.get("/api/sessions/smile-03").json())["state"] == "completed" and s,
                       what="the replay to end")
    assert session["results"]["n_frames"] == n_recorded
    assert session["runs"][-1] == {**session["runs"][-1], "kind": "replay", "outcome": "completed",
                                   "source": "smile-01"}
    job = live.controller.jobs[-1]
    assert job.source_recording.name == "recording.h5" and job.source_recording.parent.name == "smile-01"
    assert job.recording_path is None and job.results_path.parent.name == "smile-03"
    # Replaying again without overwrite would throw the results away: refused.
    r = client.post("/api/sessions/smile-03/replay", json={"source": "smile-01"})
    assert r.status_code == 409 and "overwrite" in r.json()["detail"]


def test_errors_are_4xx_with_a_clear_message(client, live):
    assert client.post("/api/sessions", json={"name": "a"}).status_code == 201
    cases = [
        (client.post("/api/sessions", json={"name": "a"}), 409, "exists already"),
        (client.get("/api/sessions/nobody"), 404, "no such session"),
        (client.post("/api/sessions/a/recording/stop"), 409, "is not recording"),
        (client.post("/api/sessions/a/stop"), 409, "is not anything"),
        (client.post("/api/sessions/a/replay", json={}), 409, "has no recording"),
        (client.post("/api/sessions/a/replay", json={"source": "nobody"}), 404, "'nobody': no such session"),
        (client.get("/api/sessions/a/results/meshes.h5"), 404, "has no tracked results"),
        (client.get("/api/sessions/a/recording.h5"), 404, "has no recording"),
    ]
    for response, code, words in cases:
        assert response.status_code == code, (response.request.url, response.text)
        assert words in response.json()["detail"], response.json()
    r = client.post("/api/sessions/a/tracking/start", json={"duration_s": -1})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "duration_s"
    r = client.post("/api/sessions", json={"name": "x", "colour": "red"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "colour"


def test_a_run_that_fails_says_why(tmp_path):
    from tests.rig.service.conftest import LiveServer
    from tests.rig.service.fakes import FakeController

    import httpx

    with LiveServer(tmp_path / "d", controller=FakeController(fail_after=3)) as live, \
            httpx.Client(base_url=live.url, timeout=10) as client:
        client.post("/api/sessions", json={"name": "f"})
        assert client.post("/api/sessions/f/tracking/start", json={}).status_code == 200
        s = wait_for(lambda: (s := client.get("/api/sessions/f").json())["state"] == "failed" and s, what="failure")
        assert "fake camera stopped answering" in s["error"] and s["runs"][-1]["outcome"] == "failed"
        assert "fake camera stopped answering" in client.get("/api/sessions/f/status").json()["error"]
    with LiveServer(tmp_path / "e", controller=FakeController(refuse="the camera is unplugged")) as live, \
            httpx.Client(base_url=live.url, timeout=10) as client:
        client.post("/api/sessions", json={"name": "g"})
        r = client.post("/api/sessions/g/recording/start")
        assert r.status_code == 409 and "the camera is unplugged" in r.json()["detail"]
        assert client.get("/api/sessions/g").json()["state"] == "created"


def test_health_and_dashboard_are_served(client):
    h = client.get("/api/health").json()
    assert h == {"ok": True, "version": "1", "controller": "fake controller (tests)", "token_required": False}
    r = client.get("/")
    assert r.status_code == 200 and "<canvas" in r.text
    for asset in ("app.js", "view3d.js", "plots.js", "style.css"):
        assert client.get(f"/static/{asset}").status_code == 200, asset


def test_live_events_carry_the_run_s_data(client, live):
    """The event stream: the session, status figures, JPEG previews, the topology and meshes, as the run made them."""
    import base64
    import threading

    import cv2
    import httpx

    client.post("/api/sessions", json={"name": "ev"})
    events: list[tuple[str, dict]] = []
    ready = threading.Event()

    def listen():
        with httpx.Client(timeout=httpx.Timeout(10, read=30)) as c, \
                c.stream("GET", f"{live.url}/api/sessions/ev/events") as r:
            assert r.headers["content-type"].startswith("text/event-stream")
            kind = None
            for line in r.iter_lines():
                if line.startswith("event: "):
                    kind = line[7:]
                elif line.startswith("data: "):
                    events.append((kind, json.loads(line[6:])))
                    ready.set()
                    if sum(k == "mesh" for k, _ in events) >= 3 and any(k == "preview" for k, _ in events):
                        return

    t = threading.Thread(target=listen, daemon=True)
    t.start()
    assert ready.wait(10)  # subscribed: the session's own event came first
    assert events[0][0] == "session" and events[0][1]["state"] == "created"
    client.post("/api/sessions/ev/tracking/start", json={"record": False})
    t.join(20)
    assert not t.is_alive(), [k for k, _ in events]
    client.post("/api/sessions/ev/stop")

    kinds = [k for k, _ in events]
    topology = next(d for k, d in events if k == "topology")
    faces_sent = np.frombuffer(base64.b64decode(topology["faces"]), "<i4").reshape(-1, 3)
    np.testing.assert_array_equal(faces_sent, faces())
    assert kinds.index("topology") < kinds.index("mesh")
    for _, d in (e for e in events if e[0] == "mesh"):
        v = np.frombuffer(base64.b64decode(d["vertices"]), "<f4").reshape(d["n"], 3)
        np.testing.assert_array_equal(v, surface(d["frame"]))
        assert d["residual_rms_mm"] == pytest.approx(residual(d["frame"])) and d["latency_ms"] == 12.0
    # Meshes are throttled (4 per second by default) while the run makes 20.
    frames = [d["frame"] for k, d in events if k == "mesh"]
    assert frames == sorted(frames) and min(np.diff(frames)) >= 3
    p = next(d for k, d in events if k == "preview")
    image = cv2.imdecode(np.frombuffer(base64.b64decode(p["jpeg"]), np.uint8), cv2.IMREAD_GRAYSCALE)
    expected = np.tile(camera_frame(p["frame"]), (4, 4))  # 192 x 256: under the 320 px preview width, not scaled
    assert image.shape == expected.shape == (p["height"], p["width"])
    assert np.abs(image.astype(float) - expected).mean() < 6.0  # JPEG at quality 80
    assert any(k == "status" and d["running"] for k, d in events)


@pytest.mark.parametrize("kind, has_results, expected", [
    ("track", False, 409),   # tracking, its results file not listed yet (before its first block): busy, not missing
    ("track", True, 409),
    ("record", False, 404),  # a recording run makes no results: there are none
    (None, False, 404),
    (None, True, None),
])
def test_results_while_a_run_goes_are_busy_not_missing(kind, has_results, expected):
    from types import SimpleNamespace

    from fastapi import HTTPException

    from rig.service.models import RunKind
    from rig.service.routers.files import _check_results

    active = {} if kind is None else {"s": SimpleNamespace(kind=RunKind(kind))}
    session = SimpleNamespace(name="s", results=object() if has_results else None,
                              state=SimpleNamespace(value="tracking" if kind else "completed"))
    if expected is None:
        _check_results(SimpleNamespace(active=active), session)
        return
    with pytest.raises(HTTPException) as raised:
        _check_results(SimpleNamespace(active=active), session)
    assert raised.value.status_code == expected
