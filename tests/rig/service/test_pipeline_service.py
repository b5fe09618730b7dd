"""End to end on real sockets: the service on uvicorn drives rig.pipeline (decoder and tracking worker in their
own processes, ZeroMQ between them); a session is tracked live and recorded, downloaded, and replayed."""

from __future__ import annotations

import io
import json
import threading
import zipfile

import h5py
import httpx
import numpy as np
import pytest

pytest.importorskip("rig.pipeline", reason="rig.pipeline is not built yet")

from rig.service.pipeline_controller import PipelineController  # noqa: E402
from tests.rig.service.conftest import LiveServer, wait_for  # noqa: E402

N_SETS = 6

pytestmark = pytest.mark.slow


def _listen(url: str, kinds: dict, stop: threading.Event) -> None:
    with httpx.Client(timeout=httpx.Timeout(10, read=None)) as c, c.stream("GET", url) as r:
        for line in r.iter_lines():
            if line.startswith("event: "):
                kind = line[7:]
                kinds[kind] = kinds.get(kind, 0) + 1
            if stop.is_set():
                return


def test_live_tracking_recording_downloads_and_replay(tmp_path):
    from rig.sim.sequence import subject_scene
    from tracker.evaluate import marker_errors

    controller = PipelineController(clock="simulated", n_sets=N_SETS)
    with LiveServer(tmp_path / "data", controller=controller) as live, \
            httpx.Client(base_url=live.url, timeout=60) as c:
        assert c.get("/api/health").json()["controller"].startswith("pipeline")
        c.post("/api/sessions", json={"name": "live"})
        kinds: dict = {}
        stop = threading.Event()
        listener = threading.Thread(target=_listen, args=(f"{live.url}/api/sessions/live/events", kinds, stop),
                                    daemon=True)
        listener.start()
        r = c.post("/api/sessions/live/tracking/start", json={"record": True})
        assert r.status_code == 200, r.text
        session = wait_for(lambda: (s := c.get("/api/sessions/live").json())["state"] != "tracking" and s,
                           timeout_s=240, what="the live session to end")
        stop.set()
        assert session["state"] == "completed", session
        assert session["recording"]["n_frames"] == 3 * N_SETS and session["recording"]["complete"] is True
        assert session["results"]["n_frames"] == N_SETS
        status = c.get("/api/sessions/live/status").json()
        assert status["tracked"] == N_SETS and status["dropped_lossless"] == 0 and status["dropped_frames"] == 0
        assert status["latency_p50_ms"] > 0 and 0 < status["residual_rms_mm"] < 1.0
        # The browsers got the live data.
        assert {"session", "status", "preview", "cloud", "topology", "mesh"} <= set(kinds), kinds

        with h5py.File(io.BytesIO(c.get("/api/sessions/live/results/meshes.h5").content), "r") as f:
            vertices, faces, set_time = f["vertices"][()], f["faces"][()], f["set_time"][()]
        assert vertices.shape[0] == N_SETS and np.isfinite(vertices).all()
        with zipfile.ZipFile(io.BytesIO(c.get("/api/sessions/live/results/meshes_obj.zip").content)) as zf:
            assert len([n for n in zf.namelist() if n.endswith(".obj")]) == N_SETS
        p = c.get("/api/sessions/live/results/parameters.json").json()
        assert len(p["parameters"]) == N_SETS and len(p["parameter_names"]) == len(p["parameters"][0]) > 0

        # Markers: the subject's truth at each set's time, errors as tracker.evaluate computes them.
        m = c.get("/api/sessions/live/results/markers.json").json()
        scene = subject_scene({})
        truth = np.stack([scene.markers_at(t) for t in set_time])
        expected = marker_errors(vertices, faces.astype(np.int64), truth, tuple(scene.marker_names))
        assert m["marker_names"] == list(scene.marker_names)
        np.testing.assert_allclose(np.array(m["error_mm"], float), expected.error, atol=1e-3)
        rms = float(np.sqrt(np.mean(np.square(m["error_mm"]))))
        assert rms < 2.0, f"marker RMS error {rms:.2f} mm"

        # Replay the recording into a new session: the same scans, tracked the same way.
        c.post("/api/sessions", json={"name": "again"})
        assert c.post("/api/sessions/again/replay", json={"source": "live"}).status_code == 200
        again = wait_for(lambda: (s := c.get("/api/sessions/again").json())["state"] != "replaying" and s,
                         timeout_s=240, what="the replay to end")
        assert again["state"] == "completed" and again["results"]["n_frames"] == N_SETS
        with h5py.File(io.BytesIO(c.get("/api/sessions/again/results/meshes.h5").content), "r") as f:
            replayed = f["vertices"][()]
        np.testing.assert_allclose(replayed, vertices, atol=0.05)
        m2 = c.get("/api/sessions/again/results/markers.json").json()
        np.testing.assert_allclose(np.array(m2["error_mm"], float), np.array(m["error_mm"], float), atol=0.05)
        print(json.dumps({"marker_rms_mm": rms, "latency_p50_ms": status["latency_p50_ms"],
                          "fps": status["fps"]}))


def test_the_pipeline_controller_refuses_a_recording_it_cannot_replay(tmp_path):
    from rig.devices import Frame
    from rig.patterns import PatternSpec
    from rig.record import Recorder
    from rig.service.controller import RecordingUnreadable
    from rig.sim.calibration import simulated_calibration

    controller = PipelineController(clock="simulated")
    calibration = simulated_calibration()
    good = tmp_path / "good.h5"
    with Recorder(good, calibration, PatternSpec()) as rec:
        w, h = calibration.camera_size
        for k in range(3):
            rec.write(Frame(image=np.zeros((h, w), np.uint8), trigger_index=k, timestamp=k / 120,
                            pattern_index=k, exposure_us=8000.0))
    controller.check_recording(good)
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"\0" * 4096 + good.read_bytes()[4096:])
    with pytest.raises(RecordingUnreadable, match=r"bad\.h5: not a readable HDF5 file"):
        controller.check_recording(bad)
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["frames"] = np.zeros((3, 4, 4), np.uint8)
    with pytest.raises(RecordingUnreadable, match=r"other\.h5"):
        controller.check_recording(tmp_path / "other.h5")
