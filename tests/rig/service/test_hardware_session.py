"""A session of the service runs against the fake DLPC350 transport exactly as against the simulated projector.

The service (real uvicorn on 127.0.0.1, driven over HTTP) is started with a rig configuration of the DLPC350
driver on the fake HID transport (the emulated controller) and pylon's camera emulator, which replays fringe
sets of the moving subject rendered by a record-only session on the simulated rig. The same tracking session
(same first-frame landmarks) on the simulated rig and on the emulated hardware must record the same frames
under the same trigger indices, show the projector's patterns in order, decode the same scans and so track
the same meshes. Without landmarks the hardware rig records (no tracking worker) and refuses to track.

Skipped, with the reason, without pypylon or its emulator; only the emulator's transport layer is asked.
"""

from __future__ import annotations

import io
import os
import re

import cv2
import h5py
import httpx
import numpy as np
import pytest
import yaml

from rig.calibration import save_calibration
from rig.service.pipeline_controller import PipelineController
from rig.sim.calibration import simulated_calibration
from tests.rig.service.conftest import LiveServer, wait_for

N_SETS = 3
SEED = 4
EMU = "BaslerCamEmu"

os.environ.setdefault("PYLON_CAMEMU", "1")  # before pylon's transport-layer factory is first made


@pytest.fixture(scope="module")
def emulator_present():
    pylon = pytest.importorskip("pypylon.pylon", reason="pypylon is not installed (pip install 'facetrack[basler]')")
    tl = pylon.TlFactory.GetInstance().CreateTl(EMU)
    if tl is None or not list(tl.EnumerateDevices()):
        pytest.skip("pylon's camera emulator isn't available (PYLON_CAMEMU was set too late?)")


def emulated_rig(folder, images) -> str:
    """A rig configuration of the emulated DLPC350 and the pylon emulator replaying ``images`` in order."""
    (folder / "img").mkdir(parents=True)
    for k, image in enumerate(images):
        assert cv2.imwrite(str(folder / "img" / f"{k:04d}.png"), image)
    save_calibration(simulated_calibration(), folder / "cal.yaml")
    config = {"projector": {"backend": "dlpc350", "transport": "emulated"},
              "camera": {"backend": "basler", "device_class": EMU, "emulator_images": "img", "size": [640, 480],
                         "frame_timeout_s": 5.0},  # a loaded machine: the emulator may take a while
              "calibration": "cal.yaml"}
    (folder / "rig.yaml").write_text(yaml.safe_dump(config))
    return str(folder / "rig.yaml")


def run_session(c: httpx.Client, name: str, action: str, body: dict | None = None, timeout_s: float = 180) -> dict:
    """Create session ``name``, start ``action`` (recording or tracking), wait until it ended; the session."""
    assert c.post("/api/sessions", json={"name": name}).status_code == 201
    busy = {"recording": "recording", "tracking": "tracking"}[action]
    r = c.post(f"/api/sessions/{name}/{action}/start", json=body or {})
    assert r.status_code == 200, r.text
    return wait_for(lambda: (s := c.get(f"/api/sessions/{name}").json())["state"] != busy and s,
                    timeout_s=timeout_s, what=f"session {name} to end")


def _read_recording(content: bytes) -> dict:
    import tempfile

    from rig.record import Recording

    with tempfile.NamedTemporaryFile(suffix=".h5") as tmp:
        tmp.write(content)
        tmp.flush()
        with Recording.open(tmp.name) as rec:
            return {"frames": np.array(rec.frames[:]), "triggers": rec.trigger_indices[:].copy(),
                    "timestamps": rec.timestamps[:].copy(), "settings": dict(rec.settings)}


def first_frame_landmarks(recording: dict) -> dict:
    """The subject's true landmarks at the first set's time, those on its scan (a landmark detector's answer)."""
    from rig.decode import Decoder
    from rig.patterns import PatternSpec
    from rig.sim.sequence import subject_scene
    from rig.sim.subject import landmarks_on_scan

    scan = Decoder(simulated_calibration(), PatternSpec()).decode(recording["frames"][:3])
    assert scan.status.ok
    t = float(np.mean(recording["timestamps"][:3])) + 8000e-6 / 2
    lm = landmarks_on_scan(subject_scene({}).landmarks_at(t), scan.xyz)
    assert len(lm) >= 6
    return {int(k): [float(c) for c in v] for k, v in lm.items()}


@pytest.mark.slow
def test_tracking_session_on_the_fake_dlpc350_and_the_emulator_matches_the_simulated_rig(emulator_present, tmp_path):
    # 1. Render: a record-only session of the moving subject on the simulated rig.
    with LiveServer(tmp_path / "render", controller=PipelineController(clock="simulated", n_sets=N_SETS,
                                                                        seed=SEED)) as live, \
            httpx.Client(base_url=live.url, timeout=60) as c:
        rendered_session = run_session(c, "render", "recording")
        assert rendered_session["state"] == "completed", rendered_session
        rendered = _read_recording(c.get("/api/sessions/render/recording.h5").content)
    assert len(rendered["frames"]) == 3 * N_SETS
    landmarks = first_frame_landmarks(rendered)

    # 2. The tracking session on the simulated rig, and 3. the same on the emulated hardware.
    out = {}
    rig_config = emulated_rig(tmp_path / "rig", rendered["frames"])
    for name, controller in (
            ("sim", PipelineController(clock="simulated", n_sets=N_SETS, seed=SEED, landmarks=landmarks)),
            ("hw", PipelineController(rig_config=rig_config, n_sets=N_SETS, landmarks=landmarks))):
        with LiveServer(tmp_path / name, controller=controller) as live, \
                httpx.Client(base_url=live.url, timeout=60) as c:
            health = c.get("/api/health").json()
            session = run_session(c, name, "tracking", {"record": True})
            status = c.get(f"/api/sessions/{name}/status").json()
            with h5py.File(io.BytesIO(c.get(f"/api/sessions/{name}/results/meshes.h5").content), "r") as f:
                vertices = f["vertices"][()]
            out[name] = {"health": health, "session": session, "status": status, "vertices": vertices,
                         "recording": _read_recording(c.get(f"/api/sessions/{name}/recording.h5").content),
                         "pipeline": controller._runs[-1].pipeline.status().to_dict()}

    sim, hw = out["sim"], out["hw"]
    assert "rig configuration" in hw["health"]["controller"] and "dlpc350 (emulated)" in hw["health"]["controller"]
    for s in (sim, hw):
        assert s["session"]["state"] == "completed", s["session"]
        assert s["session"]["recording"]["n_frames"] == 3 * N_SETS and s["session"]["recording"]["complete"]
        assert s["session"]["results"]["n_frames"] == N_SETS
        assert s["status"]["tracked"] == N_SETS and s["status"]["dropped_frames"] == 0
        assert s["status"]["dropped_lossless"] == 0 and 0 < s["status"]["residual_rms_mm"] < 1.0
        assert s["vertices"].shape[0] == N_SETS and np.isfinite(s["vertices"]).all()
    # the same frames under the same trigger indices: the ones the simulated rig rendered
    assert hw["recording"]["triggers"].tolist() == sim["recording"]["triggers"].tolist() == list(range(3 * N_SETS))
    np.testing.assert_array_equal(sim["recording"]["frames"], rendered["frames"])
    np.testing.assert_array_equal(hw["recording"]["frames"], rendered["frames"])
    assert hw["recording"]["settings"]["devices"]["projector_transport"] == "emulated"
    # the projector showed its LUT in order, one pattern per camera frame
    assert hw["pipeline"]["hardware"]["projector_shown"] == [0, 1, 2] * N_SETS
    # the same scans and landmarks give the same tracked meshes (the tracker doesn't use the frame times)
    np.testing.assert_array_equal(hw["vertices"], sim["vertices"])
    print(f"hardware vs simulated session: max vertex difference "
          f"{float(np.max(np.abs(hw['vertices'] - sim['vertices']))):.2e} mm; residual "
          f"{hw['status']['residual_rms_mm']:.3f} mm")


def test_without_landmarks_the_hardware_rig_tracks_whatever_face_it_finds_and_records_every_frame(
        emulator_present, tmp_path):
    """No landmarks given: the tracking worker searches the scans for a face itself. Camera noise holds
    none, so every frame is marked "no face in view", and the recording keeps every frame."""
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (6, 480, 640), dtype=np.uint8)
    controller = PipelineController(rig_config=emulated_rig(tmp_path / "rig", images), n_sets=2)
    with LiveServer(tmp_path / "data", controller=controller) as live, \
            httpx.Client(base_url=live.url, timeout=60) as c:
        session = run_session(c, "t", "tracking", {"record": True})
        assert session["state"] == "completed", session
        status = c.get("/api/sessions/t/status").json()
        assert status["tracked"] == 0 and status["dropped_frames"] == 0
        recording = _read_recording(c.get("/api/sessions/t/recording.h5").content)
        tracked = controller._runs[-1].pipeline.status().to_dict()
        record_only = run_session(c, "r", "recording")
        assert record_only["state"] == "completed" and record_only["results"] is None
    np.testing.assert_array_equal(recording["frames"], images)
    assert tracked["tracking"] is True and tracked["worker"]["stats"]["face"] != "tracking", tracked["worker"]
    pipeline = controller._runs[-1].pipeline.status().to_dict()
    assert pipeline["tracking"] is False and pipeline["worker"]["pids"] == []  # record-only: no tracking worker
    assert pipeline["hardware"]["projector_shown"] == [0, 1, 2, 0, 1, 2]


def test_a_timed_recording_on_the_emulated_rig_stops_the_devices_after_its_duration(emulator_present, tmp_path):
    """``duration_s`` counts from the first frame (starting the processes and the devices takes seconds here)."""
    rng = np.random.default_rng(1)
    images = rng.integers(0, 256, (6, 480, 640), dtype=np.uint8)
    controller = PipelineController(rig_config=emulated_rig(tmp_path / "rig", images))
    with LiveServer(tmp_path / "data", controller=controller) as live, \
            httpx.Client(base_url=live.url, timeout=60) as c:
        session = run_session(c, "timed", "recording", {"duration_s": 1.0})
        assert session["state"] == "completed", session
        recording = _read_recording(c.get("/api/sessions/timed/recording.h5").content)
    n = len(recording["frames"])
    assert n >= 3 and session["recording"]["n_frames"] == n
    assert recording["triggers"].tolist() == list(range(n))
    for k in range(n):  # the emulator's images in name order, starting over after the last
        np.testing.assert_array_equal(recording["frames"][k], images[k % 6])
    report = controller._runs[-1].pipeline.status().hardware
    assert report["projector_shown"] == [k % 3 for k in range(report["projector_shown_count"])]
    assert report["projector_shown_count"] == n  # one pattern per frame; nothing shown after the stop


@pytest.mark.parametrize("args, message", [
    (["--rig-config", "{folder}/bad.yaml"], "--rig-config: rig configuration .*bad.yaml: .*camera.size"),
    (["--rig-config", "{folder}/none.yaml"], "--rig-config: .*none.yaml"),
    (["--config", "{folder}/bad.yaml"], "--rig-config: rig configuration .*bad.yaml: .*camera.size"),  # the unit's
    (["--landmarks", "{folder}/lm.json"], r"--landmarks: landmarks .*lm.json: expected iBUG numbers 1..68 as keys, "
                                           r"got '99'"),
])
def test_rig_serve_names_the_bad_option(tmp_path, capsys, args, message):
    from rig.cli import main

    save_calibration(simulated_calibration(), tmp_path / "cal.yaml")
    (tmp_path / "bad.yaml").write_text("projector: {backend: dlpc350, transport: emulated}\n"
                                       "camera: {backend: basler, size: [0, 480]}\ncalibration: cal.yaml\n")
    (tmp_path / "lm.json").write_text('{"31": [0, 0, 800], "99": [1, 2, 3]}')
    argv = ["serve", "--data-dir", str(tmp_path / "data"), "--port", "0"] + [a.format(folder=tmp_path) for a in args]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
