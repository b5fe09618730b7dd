"""CaptureLoop on the simulated rig: its sets decode like SimulatedRig.capture_set's, and to the truth."""

import threading

import numpy as np
import pytest

from rig.capture import CaptureLoop
from rig.decode import Decoder
from rig.devices import CameraSettings, DeviceError, PatternSequence, TriggerMode
from rig.patterns import PatternSpec
from rig.sim.calibration import simulated_calibration
from rig.sim.devices import SimulatedRig
from rig.sim.scenes import face_scene


@pytest.fixture(scope="module")
def scene():
    return face_scene()


@pytest.fixture(scope="module")
def decoder():
    return Decoder(simulated_calibration(), PatternSpec())


def _depth_error(scan, truth_xyz):
    both = scan.mask & np.isfinite(truth_xyz[..., 2])
    return both.sum(), np.abs(scan.xyz[..., 2][both] - truth_xyz[..., 2][both])


def test_first_set_is_the_capture_set_of_a_twin_rig_and_decodes_to_the_same_scan(scene, decoder):
    reference = SimulatedRig(scene, rng=11).capture_set()
    rig = SimulatedRig(scene, rng=11)
    with CaptureLoop(rig.projector, rig.camera) as loop:
        sets = list(loop.sets(3))
    first = sets[0]
    assert first.index == 0 and first.trigger_indices.tolist() == [0, 1, 2]
    np.testing.assert_array_equal(first.timestamps, reference.timestamps)
    np.testing.assert_array_equal(first.images, reference.images)
    live, ref = decoder.decode(first.images), decoder.decode(reference.images)
    np.testing.assert_array_equal(live.xyz, ref.xyz)
    # every later set of the static face decodes to the truth (known figure: 0.13 mm median, 0.25 mm RMS)
    truth = reference.truth
    lit = (truth.seen & truth.lit).sum()
    for s in sets:
        n, err = _depth_error(decoder.decode(s.images), truth.xyz)
        assert n > 0.9 * lit
        assert np.median(err) < 0.2 and np.sqrt(np.mean(err ** 2)) < 0.4
    assert [s.index for s in sets] == [0, 1, 2]
    assert loop.stats.dropped == 0 and loop.stats.sets == 3
    assert not rig.camera.is_connected and not rig.projector.is_connected  # the loop connected, the loop closed


def test_sliding_windows_are_in_projection_order_and_decode_to_the_truth(scene, decoder):
    rig = SimulatedRig(scene, rng=12)
    truth = SimulatedRig(scene, rng=12).capture_set().truth
    with CaptureLoop(rig.projector, rig.camera, mode="sliding") as loop:
        sets = list(loop.sets(3))
    assert [s.index for s in sets] == [2, 3, 4]
    assert sets[1].trigger_indices.tolist() == [3, 1, 2]  # patterns 0, 1, 2
    for s in sets:
        n, err = _depth_error(decoder.decode(s.images), truth.xyz)
        assert n > 0.9 * (truth.seen & truth.lit).sum()
        assert np.median(err) < 0.2


def test_a_camera_too_slow_for_the_projector_drops_every_other_frame_and_no_set_is_misgrouped(scene):
    # 8000 µs exposure + 400 µs readout > the 8333 µs period: the camera skips every other trigger
    rig = SimulatedRig(scene, rng=13, camera_readout_us=400.0)
    for mode in ("set", "sliding"):
        with CaptureLoop(rig.projector, rig.camera, mode=mode) as loop:
            steps = list(loop.steps(12))
        assert [s.frame.trigger_index for s in steps] == list(range(0, 24, 2))
        assert all(not s.sets for s in steps)
        # 1, 3, .., 17 given up; 19 and 21 are still within the reordering window of frame 22
        assert loop.stats.frames == 12 and loop.stats.dropped == 9 and loop.stats.sets == 0


def test_software_triggered_projector_and_camera(scene, decoder):
    rig = SimulatedRig(scene, rng=14)
    truth = SimulatedRig(scene, rng=14).capture_set().truth
    loop = CaptureLoop(rig.projector, rig.camera, sequence=PatternSequence(trigger_mode=TriggerMode.software),
                       camera_settings=CameraSettings(trigger_mode=TriggerMode.software))
    with loop:
        (s,) = list(loop.sets(1))
    assert s.trigger_indices.tolist() == [0, 1, 2]
    n, err = _depth_error(decoder.decode(s.images), truth.xyz)
    assert n > 0.9 * (truth.seen & truth.lit).sum() and np.median(err) < 0.2


def test_run_in_a_thread_until_asked_to_stop(scene):
    rig = SimulatedRig(scene, rng=15)
    loop = CaptureLoop(rig.projector, rig.camera)
    got = []

    def on_step(step):
        got.append(step.frame.trigger_index)
        if len(got) == 7:
            loop.request_stop()

    worker = threading.Thread(target=loop.run, args=(on_step,))
    worker.start()
    worker.join(timeout=60)
    assert not worker.is_alive()
    assert got == list(range(7)) and loop.stats.sets == 2 and not loop.is_running


def test_host_time_and_settings(scene):
    rig = SimulatedRig(scene, rng=16)
    with CaptureLoop(rig.projector, rig.camera) as loop:
        step = loop.read()
        settings = loop.settings()
    assert step.host_time > 1.7e9  # time.time(), s since 1970
    assert settings["sequence"]["period_us"] == 8333 and settings["camera_settings"]["trigger_mode"] == "external"
    assert settings["projector"] == "SimProjector" and settings["n_patterns"] == 3
    assert type(settings["mode"]) is str and settings["mode"] == "set"  # a plain string in recordings


def test_wrong_use_is_refused(scene):
    rig = SimulatedRig(scene, rng=17)
    with pytest.raises(ValueError, match="camera_settings.trigger_mode: with the projector on its own timer"):
        CaptureLoop(rig.projector, rig.camera, camera_settings=CameraSettings(trigger_mode=TriggerMode.internal))
    with pytest.raises(ValueError, match=r"patterns: expected \(3, H, W\) uint8"):
        CaptureLoop(rig.projector, rig.camera, patterns=np.zeros((4, 1140, 912), np.uint8))
    with pytest.raises(ValueError, match="sequence.repeat"):
        CaptureLoop(rig.projector, rig.camera, sequence=PatternSequence(repeat=False))
    with pytest.raises(TypeError, match="camera: expected a rig.devices.Camera"):
        CaptureLoop(rig.projector, object())
    loop = CaptureLoop(rig.projector, rig.camera)
    with pytest.raises(DeviceError, match="read\\(\\) needs a started loop"):
        loop.read()


def test_frames_stop_at_the_count_or_when_the_callers_event_is_set(scene):
    rig = SimulatedRig(scene, rng=17)
    stop = threading.Event()
    with CaptureLoop(rig.projector, rig.camera) as loop:
        assert [f.trigger_index for f in loop.frames(2, stop)] == [0, 1]
        got = []
        for frame in loop.frames(None, stop):
            got.append(frame.trigger_index)
            if len(got) == 3:
                stop.set()
    assert got == [2, 3, 4]
