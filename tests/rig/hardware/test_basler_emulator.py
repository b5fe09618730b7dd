"""Basler backend on pylon's camera emulator (PYLON_CAMEMU): SFNC settings read back, a triggered
sequence captured through the Camera interface with the DLPC350 (emulated) driving the triggers, and the
capture loop recording and decoding a face through both.

Skipped, with the reason, when pypylon isn't installed (extra ``basler``).
"""

import math
import os

import cv2
import numpy as np
import pytest

from rig.devices import Camera, CameraSettings, DeviceError, DeviceTimeout, PatternSequence, TriggerMode
from rig.hardware.dlpc350 import DLPC350Projector
from rig.hardware.dlpc350.emulator import EmulatedDLPC350
from rig.hardware.errors import DeviceNotFound
from rig.hardware.testing import FakeHidTransport
from rig.patterns import PatternSpec, fringe_patterns, pack_dlpc350

os.environ.setdefault("PYLON_CAMEMU", "1")  # before pylon's transport-layer factory is first made
pylon = pytest.importorskip("pypylon.pylon", reason="pypylon is not installed (pip install 'facetrack[basler]')")

from rig.hardware.basler import BaslerCamera  # noqa: E402

SIZE = (640, 480)


EMU = "BaslerCamEmu"  # only the emulator's transport layer: no GigE discovery broadcast on the network


@pytest.fixture(scope="module")
def emulator_present():
    tl = pylon.TlFactory.GetInstance().CreateTl(EMU)
    found = list(tl.EnumerateDevices()) if tl is not None else []
    if not found:
        pytest.skip("pylon's camera emulator isn't available (PYLON_CAMEMU was set too late?)")
    return found[0].GetSerialNumber()


@pytest.fixture
def images(tmp_path):
    """Three camera images the emulator replays in name order."""
    rng = np.random.default_rng(6)
    out = []
    for k in range(3):
        im = rng.integers(0, 256, SIZE[::-1], dtype=np.uint8)
        assert cv2.imwrite(str(tmp_path / f"{k:02d}.png"), im)
        out.append(im)
    return tmp_path, out


def node(camera, name):
    return camera._camera.GetNodeMap().GetNode(name).GetValue()


def test_sfnc_settings_reach_the_camera(emulator_present):
    camera = BaslerCamera(emulator_present, trigger_source="Line1", trigger_activation="FallingEdge",
                          device_class=EMU)
    with camera as cam:
        assert isinstance(cam, Camera)
        cam.configure(CameraSettings(exposure_us=5000, gain=2.0, trigger_mode=TriggerMode.external))
        assert node(cam, "TriggerSelector") == "FrameStart" and node(cam, "TriggerMode") == "On"
        assert node(cam, "TriggerSource") == "Line1" and node(cam, "TriggerActivation") == "FallingEdge"
        assert node(cam, "ExposureTime") == pytest.approx(5000.0)
        assert node(cam, "Gain") == pytest.approx(20 * math.log10(2.0), abs=0.05)  # dB
        assert node(cam, "PixelFormat") == "Mono8"
        cam.configure(CameraSettings(trigger_mode=TriggerMode.internal, frame_period_us=10000))
        assert node(cam, "TriggerMode") == "Off"
        assert node(cam, "AcquisitionFrameRate") == pytest.approx(100.0, rel=1e-3)


def test_unknown_trigger_line_names_the_feature(emulator_present):
    with BaslerCamera(emulator_present, trigger_source="Line9", device_class=EMU) as cam:
        with pytest.raises(DeviceError, match=r"TriggerSource: expected one of \[.*'Line1'.*\], got 'Line9'"):
            cam.configure(CameraSettings(trigger_mode=TriggerMode.external))


def test_missing_camera_lists_what_pylon_sees(emulator_present):
    with pytest.raises(DeviceNotFound, match=f"basler camera nope: not found.*{emulator_present}"):
        BaslerCamera("nope", device_class=EMU).connect()


def capture(projector, camera, n, timeout_s=1.0):
    """The capture loop's inner step in software trigger mode: trigger the projector, read a frame."""
    frames = []
    for _ in range(n):
        projector.trigger()
        frames.append(camera.read(timeout_s))
    return frames


def test_triggered_sequence_from_the_projector(emulator_present, images):
    folder, expected = images
    patterns = fringe_patterns(PatternSpec())
    device = EmulatedDLPC350(flash={0: pack_dlpc350(patterns)})
    projector = DLPC350Projector(FakeHidTransport(device), trigger_in=lambda: device.trigger_in(),
                                 sleep=lambda s: None)
    camera = BaslerCamera(emulator_present, device_class=EMU, emulator_images=folder, size=SIZE)
    # the wire: TRIG_OUT_1 -> camera trigger input (the emulator takes it as a software trigger)
    device.on_trigger_out.append(lambda shown: camera.trigger())
    with camera, projector:
        camera.configure(CameraSettings(exposure_us=8000, trigger_mode=TriggerMode.software))
        projector.configure(patterns, PatternSequence(trigger_mode=TriggerMode.software))
        camera.start()
        projector.start()
        frames = capture(projector, camera, 6)
        with pytest.raises(DeviceTimeout, match="no frame within 0.2 s"):
            camera.read(0.2)  # no trigger, no frame
        camera.stop()
        projector.stop()
    assert [f.trigger_index for f in frames] == list(range(6))
    assert [s.lut_index for s in device.shown] == [0, 1, 2, 0, 1, 2]
    for k, f in enumerate(frames):
        assert f.image.shape == SIZE[::-1] and f.image.dtype == np.uint8 and f.exposure_us == 8000.0
        np.testing.assert_array_equal(f.image, expected[k % 3])
    assert np.all(np.diff([f.timestamp for f in frames]) > 0)


def test_capture_loop_records_and_decodes_a_face_through_the_dlpc350_and_the_emulator(emulator_present, tmp_path):
    """The capture loop with hardware backends: the fake DLPC350 and the pylon emulator.

    The emulator replays one fringe set of the simulated face (rendered beforehand), so the
    sets the loop assembles must decode exactly like the rendered images do.
    """
    from rig.capture import CaptureLoop
    from rig.decode import Decoder
    from rig.record import Recorder, Recording
    from rig.sim.devices import SimulatedRig
    from rig.sim.scenes import face_scene

    spec = PatternSpec()
    patterns = fringe_patterns(spec)
    sim = SimulatedRig(face_scene(), rng=3)
    rendered = sim.capture_set(patterns).images
    folder = tmp_path / "emulator"  # only the images: the emulator replays every file of its folder
    folder.mkdir()
    for k, im in enumerate(rendered):
        assert cv2.imwrite(str(folder / f"{k:02d}.png"), im)
    device = EmulatedDLPC350(flash={0: pack_dlpc350(patterns)})
    projector = DLPC350Projector(FakeHidTransport(device), trigger_in=lambda: device.trigger_in(),
                                 sleep=lambda s: None)
    camera = BaslerCamera(emulator_present, device_class=EMU, emulator_images=folder, size=SIZE)
    loop = CaptureLoop(projector, camera, patterns,
                       PatternSequence(trigger_mode=TriggerMode.software),
                       CameraSettings(exposure_us=8000, trigger_mode=TriggerMode.software), spec)
    with loop, Recorder(tmp_path / "rec.h5", sim.calibration, spec, loop.settings()) as recorder:
        sets = []
        for step in loop.steps(9):
            recorder.write(step.frame, step.host_time)
            sets.extend(step.sets)
    assert [s.lut_index for s in device.shown] == [0, 1, 2] * 3
    assert [s.index for s in sets] == [0, 1, 2] and loop.stats.dropped == 0
    decoder = Decoder(sim.calibration, spec)
    expected = decoder.decode(rendered)
    assert expected.status.ok
    for s in sets:
        np.testing.assert_array_equal(s.images, rendered)
        np.testing.assert_array_equal(decoder.decode(s.images).xyz, expected.xyz)
    with Recording.open(tmp_path / "rec.h5") as recording:
        assert recording.complete and recording.n_frames == 9
        assert recording.trigger_indices.tolist() == list(range(9))
        np.testing.assert_array_equal(recording.frames[3:6], rendered)
