"""The pipeline's hardware source: the devices of a rig configuration, here the DLPC350 driver on the fake HID
transport (the emulated controller) and pylon's camera emulator replaying the simulated rig's frames.

A record-only session on the simulated rig renders a few fringe sets of the moving subject; the emulator
replays them, and the same session on the hardware source must record the same frames under the same trigger
indices, with the projector showing the patterns in order, and decode them exactly as the rendered images
decode. The configuration's new fields and the refusals are checked without devices.

The emulator tests are skipped, with the reason, without pypylon or its emulator; only the emulator's
transport layer is ever asked (no GigE discovery broadcast).
"""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from rig.calibration import load_calibration, save_calibration
from rig.config import ProjectorTransport, RigConfigError, load_rig_config, parse_rig_config
from rig.devices import TriggerMode
from rig.pipeline import Pipeline, PipelineError
from rig.sim.calibration import simulated_calibration

N_SETS = 3
EMU = "BaslerCamEmu"

os.environ.setdefault("PYLON_CAMEMU", "1")  # before pylon's transport-layer factory is first made

EMULATED = {"projector": {"backend": "dlpc350", "transport": "emulated"},
            "camera": {"backend": "basler", "device_class": EMU, "emulator_images": "img", "size": [640, 480],
                       "frame_timeout_s": 5.0},  # a loaded machine: the emulator may take a while
            "calibration": "cal.yaml"}


def write_rig_config(folder, camera=None, name="rig.yaml"):
    """A rig configuration of the emulated DLPC350 and the pylon emulator (relative paths), with its calibration."""
    import yaml

    data = {**EMULATED, "camera": {**EMULATED["camera"], **(camera or {})}}
    save_calibration(simulated_calibration(), folder / "cal.yaml")
    (folder / "img").mkdir(exist_ok=True)
    (folder / name).write_text(yaml.safe_dump(data))
    return folder / name


# ------------------------------------------------------------------------------------ the configuration


def test_emulated_transport_and_camera_emulator_are_configuration_fields(tmp_path):
    path = write_rig_config(tmp_path)
    config = load_rig_config(path)
    assert config.projector.transport is ProjectorTransport.emulated
    assert config.camera.device_class == EMU and config.camera.size == (640, 480)
    assert config.camera.emulator_images == tmp_path / "img"  # relative to the file
    # no timer and no cable: the host triggers both devices
    assert config.pattern_sequence().trigger_mode is TriggerMode.software
    assert config.camera_settings().trigger_mode is TriggerMode.software
    usb = parse_rig_config({"projector": {"backend": "dlpc350"}, "camera": {"backend": "basler"},
                            "calibration": "c.yaml"})
    assert usb.projector.transport is ProjectorTransport.usb
    assert usb.pattern_sequence().trigger_mode is TriggerMode.internal
    assert usb.camera_settings().trigger_mode is TriggerMode.external


@pytest.mark.parametrize("data, message", [
    ({"projector": {"backend": "simulated", "transport": "emulated"}}, r"projector.transport: emulated .*expected "
                                                                       r"backend dlpc350, got simulated"),
    ({"projector": {"backend": "dlpc350", "transport": "emulated", "source": "video", "framebuffer": "/dev/fb1"},
      "camera": {"backend": "basler"}}, r"projector.source: .*expected flash, got video"),
    ({"projector": {"backend": "dlpc350", "transport": "hid"}, "camera": {"backend": "basler"}},
     r"projector.transport"),
    ({"projector": {"backend": "dlpc350"}, "camera": {"backend": "basler", "device_class": EMU}},
     r"camera.device_class: .*expected projector.transport emulated, got usb"),
    ({"projector": {"backend": "dlpc350", "transport": "emulated"},
      "camera": {"backend": "basler", "emulator_images": "img"}},
     r"camera.emulator_images: .*expected device_class BaslerCamEmu, got None"),
    ({"projector": {"backend": "dlpc350", "transport": "emulated"},
      "camera": {"backend": "genicam", "device_class": EMU, "gentl_producer": "p.cti"}},
     r"camera.device_class: .*basler backend only; got backend genicam"),
    ({"projector": {"backend": "dlpc350", "transport": "emulated"},
      "camera": {"backend": "basler", "size": [640, 0]}}, r"camera.size"),
])
def test_bad_hardware_configurations_name_the_field(data, message):
    with pytest.raises(RigConfigError, match=message):
        parse_rig_config({**data, "calibration": "c.yaml"})


def test_missing_emulator_folder_names_the_field(tmp_path):
    path = write_rig_config(tmp_path, camera={"emulator_images": "nowhere"})
    with pytest.raises(RigConfigError, match=r"camera.emulator_images: no such folder .*nowhere"):
        load_rig_config(path)


def test_emulated_projector_holds_the_patterns_in_flash(tmp_path, monkeypatch):
    from rig.hardware.dlpc350 import DLPC350Projector
    from rig.hardware.dlpc350.emulator import EmulatedDLPC350
    from rig.hardware.factory import open_devices
    from rig.patterns import PatternSpec, fringe_patterns, pack_dlpc350

    monkeypatch.delenv("PYLON_CAMEMU", raising=False)
    devices = open_devices(load_rig_config(write_rig_config(tmp_path)))
    assert isinstance(devices.projector, DLPC350Projector) and isinstance(devices.emulated_projector, EmulatedDLPC350)
    np.testing.assert_array_equal(devices.emulated_projector.flash[0], pack_dlpc350(fringe_patterns(PatternSpec())))
    camera = devices.camera
    assert (camera.device_class, camera.emulator_images, camera.size) == (EMU, str(tmp_path / "img"), (640, 480))
    assert os.environ.get("PYLON_CAMEMU") == "1"  # set before pylon makes its transport layers


def test_pipeline_refuses_what_the_hardware_source_cant_do(tmp_path):
    path = write_rig_config(tmp_path)
    with pytest.raises(PipelineError, match="rig_config: the 'hardware' source needs a rig configuration"):
        Pipeline("hardware")
    with pytest.raises(PipelineError, match="rig_config: only the 'hardware' source"):
        Pipeline("simulated", rig_config=path)
    with pytest.raises(PipelineError, match=r"landmarks: tracking from the rig needs the first frame's landmarks"):
        Pipeline("hardware", rig_config=path)
    with pytest.raises(PipelineError, match=r"track: False .* a recording_path"):
        Pipeline("hardware", rig_config=path, track=False)
    for sigma in (0.0, -1.0, float("inf")):
        with pytest.raises(PipelineError, match=r"landmark_sigma_mm: expected a positive number of mm"):
            Pipeline("simulated", landmark_sigma_mm=sigma)
    bad = tmp_path / "bad.yaml"
    bad.write_text("projector: {backend: dlpc350, transport: emulated, exposure_us: 9000}\n"
                   "camera: {backend: basler}\ncalibration: cal.yaml\n")
    with pytest.raises(PipelineError, match=r"bad.yaml: .*projector.exposure_us: expected at most"):
        Pipeline("hardware", rig_config=bad, track=False, recording_path=tmp_path / "r.h5")


# ------------------------------------------------------------------------------------ sessions on the emulator


@pytest.fixture(scope="module")
def emulator_present():
    pylon = pytest.importorskip("pypylon.pylon", reason="pypylon is not installed (pip install 'facetrack[basler]')")
    tl = pylon.TlFactory.GetInstance().CreateTl(EMU)
    if tl is None or not list(tl.EnumerateDevices()):
        pytest.skip("pylon's camera emulator isn't available (PYLON_CAMEMU was set too late?)")


def record(source, path, **kwargs):
    """A record-only session (no tracking worker); returns (status, previews by set index)."""
    pipeline = Pipeline(source, n_sets=N_SETS, recording_path=path, track=False, **kwargs)
    sub = pipeline.subscribe(("preview",), maxsize=256)
    pipeline.start()
    assert pipeline.wait(120), "the session did not end within 120 s"
    previews = {}
    while (event := sub.get(timeout=0)) is not None:
        previews[int(event.data["set_index"])] = event.data["points"]
    return pipeline.status().to_dict(), previews


@pytest.fixture(scope="module")
def sessions(emulator_present, tmp_path_factory):
    """The simulated session, its frames replayed by the emulator in the hardware session."""
    from rig.record import Recording

    folder = tmp_path_factory.mktemp("hardware-source")
    sim_status, sim_previews = record("simulated", folder / "sim.h5", clock="simulated", seed=5)
    assert sim_status["state"] == "finished", sim_status["error"]
    with Recording.open(folder / "sim.h5") as rec:
        rendered, sim_triggers = np.array(rec.frames[:]), rec.trigger_indices[:].copy()
    config = write_rig_config(folder)
    for k, image in enumerate(rendered):
        assert cv2.imwrite(str(folder / "img" / f"{k:04d}.png"), image)
    hw_status, hw_previews = record("hardware", folder / "hw.h5", rig_config=config)
    assert hw_status["state"] == "finished", hw_status["error"]
    with Recording.open(folder / "hw.h5") as rec:
        hw = {"frames": np.array(rec.frames[:]), "triggers": rec.trigger_indices[:].copy(),
              "timestamps": rec.timestamps[:].copy(), "settings": dict(rec.settings), "complete": rec.complete}
    return {"folder": folder, "rendered": rendered, "sim_triggers": sim_triggers, "sim_status": sim_status,
            "sim_previews": sim_previews, "hw": hw, "hw_status": hw_status, "hw_previews": hw_previews}


def test_hardware_session_records_what_the_simulated_session_recorded(sessions):
    hw, status = sessions["hw"], sessions["hw_status"]
    assert len(hw["frames"]) == len(sessions["rendered"]) == 3 * N_SETS
    assert hw["complete"] and status["frames_recorded"] == status["frames_captured"] == 3 * N_SETS
    assert hw["triggers"].tolist() == sessions["sim_triggers"].tolist() == list(range(3 * N_SETS))
    np.testing.assert_array_equal(hw["frames"], sessions["rendered"])
    assert np.all(np.diff(hw["timestamps"]) > 0)
    assert status["sets"] == sessions["sim_status"]["sets"] == N_SETS
    assert status["drops"]["capture_dropped"] == status["drops"]["duplicated"] == 0
    assert status["tracking"] is False and status["worker"]["pids"] == []  # record-only: no tracking worker
    devices = hw["settings"]["devices"]
    assert (hw["settings"]["source"], devices["projector"], devices["projector_transport"], devices["camera"],
            devices["camera_device_class"]) == ("hardware", "DLPC350Projector", "emulated", "BaslerCamera", EMU)


def test_projector_showed_the_patterns_in_order(sessions):
    report = sessions["hw_status"]["hardware"]
    assert report["projector_shown"] == [0, 1, 2] * N_SETS  # one LUT entry per TRIG_IN_1 pulse, in order
    assert report["projector_shown_count"] == 3 * N_SETS and report["camera_lost_frames"] == 0


def test_scans_decode_as_the_rendered_images_do(sessions):
    """The previews' subsampled point clouds are the decoder's, on both sources, bit for bit."""
    from rig.decode import Decoder
    from rig.patterns import PatternSpec

    decoder = Decoder(load_calibration(sessions["folder"] / "cal.yaml"), PatternSpec())
    rendered = sessions["rendered"]
    expected = {k: decoder.decode(rendered[3 * k:3 * k + 3]) for k in range(N_SETS)}
    assert all(scan.status.ok for scan in expected.values())
    for name in ("hw_previews", "sim_previews"):
        previews = sessions[name]
        assert len(previews) >= N_SETS - 1 and set(previews) <= set(range(N_SETS)), (name, sorted(previews))
        for k, points in previews.items():
            np.testing.assert_array_equal(points, expected[k].xyz[::8, ::8], err_msg=f"{name} set {k}")


def test_camera_of_the_wrong_size_names_the_field(emulator_present, tmp_path):
    config = write_rig_config(tmp_path, camera={"size": [320, 240]})
    for k in range(3):
        assert cv2.imwrite(str(tmp_path / "img" / f"{k:04d}.png"), np.zeros((240, 320), np.uint8))
    pipeline = Pipeline("hardware", rig_config=config, n_sets=1, recording_path=tmp_path / "r.h5", track=False)
    pipeline.start()
    assert pipeline.wait(60)
    status = pipeline.status().to_dict()
    assert status["state"] == "failed"
    assert "camera.size: the camera gives 320x240 images" in status["error"] and "640x480" in status["error"]


@pytest.mark.slow
def test_a_rig_configuration_of_the_simulated_backends_records_what_the_simulated_source_does(sessions, tmp_path):
    from rig.record import Recording

    save_calibration(simulated_calibration(), tmp_path / "cal.yaml")
    (tmp_path / "rig.yaml").write_text("calibration: cal.yaml\n")  # every backend simulated by default
    status, _ = record("hardware", tmp_path / "r.h5", rig_config=tmp_path / "rig.yaml", clock="simulated", seed=5)
    assert status["state"] == "finished", status["error"]
    with Recording.open(tmp_path / "r.h5") as rec:
        np.testing.assert_array_equal(np.array(rec.frames[:]), sessions["rendered"])
        assert rec.trigger_indices[:].tolist() == sessions["sim_triggers"].tolist()
        assert rec.settings["source"] == "simulated" and rec.settings["subject"]["kind"] == "smile"


def test_the_hardware_source_resumes_when_the_projector_stops_answering(emulator_present, tmp_path):
    """The emulated LightCrafter hangs mid-session: the source resets, reloads and resumes it, and reports the
    frames lost (a gap in the trigger indices) instead of ending the session."""
    import threading

    from rig.pipeline.hardware import open_rig, rig_frames

    config = write_rig_config(tmp_path)
    for k in range(6):
        assert cv2.imwrite(str(tmp_path / "img" / f"{k:04d}.png"), np.full((480, 640), 30 * k, np.uint8))
    rig = open_rig(config)
    frames = rig_frames(rig, 8, "set", threading.Event(), projector_check_s=1e-9)  # a status query every frame
    got = [next(frames) for _ in range(4)]
    rig.devices.emulated_projector.stop_answering()
    got += list(frames)
    assert [f.trigger_index for f in got] == [0, 1, 2, 3] + list(range(6, 6 + 20))  # 4 and 5: the outage's
    report = rig.report()
    (outage,) = report["projector_outages"]
    assert outage["after_index"] == 3 and outage["lost_frames"] == 2 and "status query" in outage["cause"]
    assert report["projector_outage_frames"] == 2
    assert rig.devices.projector.recoveries == 1
    # reloaded and restarted: the controller showed its patterns from the first again, one per frame
    assert report["projector_shown"] == [0, 1, 2] * 6 + [0, 1]
    assert rig.loop.stats.dropped == 2 and rig.loop.stats.incomplete_sets == 1
