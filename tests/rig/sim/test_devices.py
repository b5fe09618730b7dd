"""The simulated projector and camera: triggering, timing and what the frames show."""

import numpy as np
import pytest

from rig.devices import Camera, CameraSettings, DeviceError, DeviceTimeout, PatternSequence, Projector, TriggerMode
from rig.patterns import PatternSpec, fringe_patterns
from rig.sim.clock import RealTimeClock, SimulatedClock
from rig.sim.devices import SimulatedRig
from rig.sim.scenes import MeshScene, plane_scene, rigid_transform


@pytest.fixture(scope="module")
def plane():
    return plane_scene()


def _levels(rig, levels):
    w, h = rig.projector.size
    return np.stack([np.full((h, w), v, np.uint8) for v in levels])


def test_devices_implement_the_interface(plane):
    rig = SimulatedRig(plane)
    assert isinstance(rig.projector, Projector) and isinstance(rig.camera, Camera)
    with rig.camera as cam, rig.projector as proj:
        assert cam.is_connected and proj.is_connected
        assert cam.size == (640, 480) and proj.size == (912, 1140)
    assert not rig.camera.is_connected and not rig.projector.is_connected


def test_free_running_sequence_triggers_the_camera_at_the_period(plane):
    rig = SimulatedRig(plane, rng=0)
    patterns = fringe_patterns(PatternSpec())
    with rig.camera as cam, rig.projector as proj:
        proj.configure(patterns, PatternSequence(exposure_us=8000, period_us=10_000))
        cam.configure(CameraSettings(exposure_us=5000.0))
        rig.clock.sleep(0.5)
        cam.start()
        proj.start()
        frames = [cam.read(timeout_s=1.0) for _ in range(7)]
    idx = [f.trigger_index for f in frames]
    assert idx == list(range(7))
    ts = np.array([f.timestamp for f in frames])
    np.testing.assert_allclose(ts, 0.5 + 0.01 * np.arange(7), atol=1e-12)
    assert [f.pattern_index for f in frames] == [0, 1, 2, 0, 1, 2, 0]
    assert all(f.image.shape == (480, 640) and f.image.dtype == np.uint8 and f.exposure_us == 5000.0
               for f in frames)
    # reading waited on the simulated clock until the last frame was exposed and read out
    assert rig.clock.now() == pytest.approx(ts[-1] + 0.005 + rig.camera.readout_us * 1e-6)


def test_each_frame_shows_its_pattern(plane):
    """Frame k's noiseless image is the scene lit by pattern k alone (known uniform levels)."""
    rig = SimulatedRig(plane, rng=1)
    levels = [40, 250, 130]
    with rig.camera as cam, rig.projector as proj:
        proj.configure(_levels(rig, levels), PatternSequence(exposure_us=8333, period_us=8333))
        cam.configure(CameraSettings(exposure_us=8000.0))
        cam.start()
        proj.start()
        frames = [cam.read(1.0) for _ in range(3)]
        truths = [cam.truth(f.trigger_index) for f in frames]
    g = truths[0].geometry
    emitted = rig.renderer.emitted(_levels(rig, levels))
    for f, tr in zip(frames, truths):
        expected = rig.renderer.radiance(g, emitted[f.pattern_index:f.pattern_index + 1], 8000.0)[0]
        np.testing.assert_allclose(tr.image, expected, rtol=1e-6)
        assert abs(f.image[tr.geometry.lit].mean() - expected[tr.geometry.lit].mean()) < 0.2
        assert tr.time == pytest.approx(f.timestamp + 0.004)
    means = [f.image.mean() for f in frames]
    assert means[0] < means[2] < means[1]


def test_capture_set_returns_one_ordered_set_with_truth(plane):
    rig = SimulatedRig(plane, rng=2)
    s = rig.capture_set(spec=PatternSpec())
    assert s.images.shape == (3, 480, 640) and s.images.dtype == np.uint8
    assert s.trigger_indices.tolist() == [0, 1, 2] and s.pattern_indices.tolist() == [0, 1, 2]
    np.testing.assert_allclose(np.diff(s.timestamps), 8333e-6, atol=1e-12)
    np.testing.assert_allclose(s.truth.times, s.timestamps + 4000e-6, atol=1e-12)
    assert s.truth.static and s.truth.reference_index == 1
    assert s.truth.images.shape == (3, 480, 640) and s.truth.noise_std.shape == (3, 480, 640)
    # a second set comes later on the same clock, with the same trigger numbering
    s2 = rig.capture_set()
    assert s2.timestamps[0] > s.timestamps[-1] and s2.trigger_indices.tolist() == [0, 1, 2]
    # the noise comes from the rig's rng only
    again = SimulatedRig(plane, rng=2).capture_set(spec=PatternSpec())
    np.testing.assert_array_equal(again.images, s.images)


def test_motion_between_exposures_is_rendered_at_each_exposure_time():
    speed = 300.0  # mm/s towards the camera
    scene = MeshScene(plane_scene(distance=800.0).mesh, pose=lambda t: rigid_transform(translation=(0, 0, -speed * t)))
    rig = SimulatedRig(scene, rng=0)
    rig.clock.sleep(0.1)
    with rig.camera as cam, rig.projector as proj:
        proj.configure(fringe_patterns(PatternSpec()), PatternSequence())
        cam.configure(CameraSettings(exposure_us=8000.0))
        cam.start()
        proj.start()
        frames = [cam.read(1.0) for _ in range(3)]
        truths = [cam.truth(f.trigger_index) for f in frames]
    centre = (240, 320)
    for f, tr in zip(frames, truths):
        mid = f.timestamp + 0.004
        assert tr.geometry.xyz[centre][2] == pytest.approx(800.0 - speed * mid, abs=1e-6)
    dz = truths[2].geometry.xyz[centre][2] - truths[0].geometry.xyz[centre][2]
    assert dz == pytest.approx(-speed * 2 * 8333e-6, abs=1e-6)
    s = rig.capture_set()
    assert not s.truth.static


def test_software_triggers(plane):
    rig = SimulatedRig(plane, rng=0)
    with rig.camera as cam, rig.projector as proj:
        proj.configure(_levels(rig, [50, 200]), PatternSequence(trigger_mode=TriggerMode.software))
        cam.configure(CameraSettings(exposure_us=4000.0))
        cam.start()
        proj.start()
        rig.clock.sleep(0.2)
        proj.trigger()
        f0 = cam.read(0.1)
        rig.clock.sleep(0.05)
        proj.trigger()
        f1 = cam.read(0.1)
        with pytest.raises(DeviceTimeout):
            cam.read(0.1)
    assert (f0.trigger_index, f1.trigger_index) == (0, 1)
    assert f0.timestamp == pytest.approx(0.2) and f1.timestamp == pytest.approx(0.2 + 0.004 + 0.0002 + 0.05)
    assert (f0.pattern_index, f1.pattern_index) == (0, 1)

    rig2 = SimulatedRig(plane, rng=0)
    with rig2.camera as cam:
        cam.configure(CameraSettings(trigger_mode=TriggerMode.software, exposure_us=1000.0))
        cam.start()
        rig2.clock.sleep(1.0)
        cam.trigger()
        f = cam.read(0.1)
    assert f.timestamp == 1.0 and f.pattern_index == -1  # the projector is dark


def test_internal_camera_trigger_free_runs(plane):
    rig = SimulatedRig(plane, rng=0)
    with rig.camera as cam:
        cam.configure(CameraSettings(trigger_mode=TriggerMode.internal, frame_period_us=20_000, exposure_us=1000.0))
        cam.start()
        ts = [cam.read(1.0).timestamp for _ in range(4)]
    np.testing.assert_allclose(ts, 0.02 * np.arange(4), atol=1e-12)


def test_an_exposure_longer_than_the_period_drops_triggers(plane):
    rig = SimulatedRig(plane, rng=0)
    with rig.camera as cam, rig.projector as proj:
        proj.configure(fringe_patterns(PatternSpec()), PatternSequence(exposure_us=5000, period_us=5000))
        cam.configure(CameraSettings(exposure_us=7000.0))
        cam.start()
        proj.start()
        frames = [cam.read(1.0) for _ in range(3)]
    assert [f.trigger_index for f in frames] == [0, 2, 4]
    assert [f.pattern_index for f in frames] == [0, 2, 1]


def test_an_exposure_spanning_two_patterns_integrates_both(plane):
    rig = SimulatedRig(plane, rng=0)
    levels = [255, 0]
    with rig.camera as cam, rig.projector as proj:
        proj.configure(_levels(rig, levels), PatternSequence(exposure_us=5000, period_us=6000))
        cam.configure(CameraSettings(exposure_us=8000.0, trigger_mode=TriggerMode.software))
        cam.start()
        proj.start()
        rig.clock.sleep(0.001)  # 1 ms into pattern 0: it shows for 4 ms more, then 1 ms dark, then pattern 1
        cam.trigger()
        f = cam.read(1.0)
        tr = cam.truth(f.trigger_index)
    g = tr.geometry
    r = rig.renderer
    white = r.radiance(g, r.emitted(_levels(rig, [255])), 8000.0)[0]
    dark = r.radiance(g, r.emitted(_levels(rig, [0])), 8000.0)[0]
    np.testing.assert_allclose(tr.image, dark + (4 / 8) * (white - dark), rtol=1e-5)
    assert f.pattern_index == 0


def test_timeouts_and_wrong_use_are_reported(plane):
    rig = SimulatedRig(plane)
    with pytest.raises(DeviceError, match="connect"):
        rig.camera.configure(CameraSettings())
    with rig.camera as cam, rig.projector as proj:
        with pytest.raises(DeviceError, match="configure"):
            cam.start()
        with pytest.raises(ValueError, match="patterns"):
            proj.configure(np.zeros((3, 100, 100), np.uint8))
        cam.configure(CameraSettings())
        with pytest.raises(DeviceError, match="started"):
            cam.read(0.1)
        cam.start()
        t0 = rig.clock.now()
        with pytest.raises(DeviceTimeout):  # the projector never started: no trigger comes
            cam.read(0.25)
        assert rig.clock.now() == pytest.approx(t0 + 0.25)
        with pytest.raises(DeviceError, match="software"):
            cam.trigger()


def test_sequence_shown_once_stops_after_its_patterns(plane):
    rig = SimulatedRig(plane, rng=0)
    with rig.camera as cam, rig.projector as proj:
        proj.configure(fringe_patterns(PatternSpec()), PatternSequence(repeat=False))
        cam.configure(CameraSettings())
        cam.start()
        proj.start()
        for _ in range(3):
            cam.read(1.0)
        with pytest.raises(DeviceTimeout):
            cam.read(0.1)


def test_real_time_clock_waits_for_the_exposure(plane):
    rig = SimulatedRig(plane, clock=RealTimeClock(), rng=0)
    with rig.camera as cam, rig.projector as proj:
        proj.configure(fringe_patterns(PatternSpec()), PatternSequence(exposure_us=20_000, period_us=20_000))
        cam.configure(CameraSettings(exposure_us=5000.0))
        cam.start()
        proj.start()
        a, b = cam.read(1.0), cam.read(1.0)
        assert rig.clock.now() >= b.timestamp + 0.005
    assert b.timestamp - a.timestamp == pytest.approx(0.02, abs=1e-9)
    assert isinstance(SimulatedClock(), type(rig.clock)) is False
