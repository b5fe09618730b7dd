"""The rig configuration becomes devices in one place, whatever the backends."""

import numpy as np
import pytest

from rig.config import parse_rig_config
from rig.devices import Camera, PatternSequence, Projector
from rig.hardware.basler import BaslerCamera
from rig.hardware.display import DisplayProjector
from rig.hardware.dlpc350 import DLPC350Projector, Leds, PatternSource
from rig.hardware.dlpc350.emulator import EmulatedDLPC350
from rig.hardware.factory import open_devices
from rig.hardware.genicam import GenICamCamera
from rig.hardware.testing import FakeHidTransport
from rig.hardware.uvc import UVCCamera
from rig.sim.clock import RealTimeClock
from rig.sim.devices import SimulatedRig
from rig.sim.scenes import plane_scene


def test_dlpc350_and_basler_from_the_configuration():
    config = parse_rig_config({
        "calibration": "c.yaml",
        "projector": {"backend": "dlpc350", "flash_images": [2, 3], "bit_depth": 7, "leds": "green",
                      "exposure_us": 5000, "period_us": 5500},
        "camera": {"backend": "basler", "serial": "4011", "exposure_us": 4000},
        "trigger": {"camera_line": "Line3", "activation": "FallingEdge", "delay_us": -1.072, "inverted": True},
    })
    device = EmulatedDLPC350()
    devices = open_devices(config, transport=FakeHidTransport(device))
    p, c = devices.projector, devices.camera
    assert isinstance(p, DLPC350Projector) and isinstance(p, Projector)
    assert (p.source, p.flash_images, p.bit_depth, p.leds) == (PatternSource.flash, (2, 3), 7, Leds.green)
    assert p.trigger_out1.inverted and p.trigger_out1.rising_delay_us == pytest.approx(-1.072)
    assert isinstance(c, BaslerCamera) and isinstance(c, Camera)
    assert (c.serial, c.trigger_source, c.trigger_activation) == ("4011", "Line3", "FallingEdge")
    with p:  # it drives the (emulated) controller
        p.configure(np.zeros((3, 1140, 912), np.uint8), config.pattern_sequence())
        assert device.exposure_us == 5000 and device.period_us == 5500 and device.trigger_out1[0] == 1


def test_genicam_and_uvc_cameras(tmp_path):
    config = parse_rig_config({"calibration": "c.yaml", "projector": {"backend": "dlpc350"},
                               "camera": {"backend": "genicam", "gentl_producer": str(tmp_path / "p.cti")}})
    cam = open_devices(config, transport=FakeHidTransport()).camera
    assert isinstance(cam, GenICamCamera) and cam.producer == tmp_path / "p.cti"

    class Out:
        frame_period_us = None

        def show(self, frame):
            pass

    config = parse_rig_config({"calibration": "c.yaml", "trigger": {"mode": "software", "settle_ms": 80},
                               "projector": {"backend": "display", "framebuffer": "/dev/fb1", "size": [800, 600]},
                               "camera": {"backend": "uvc", "device": 2}})
    devices = open_devices(config, video_output=Out())
    assert isinstance(devices.projector, DisplayProjector) and devices.projector.size == (800, 600)
    assert isinstance(devices.camera, UVCCamera) and devices.camera.settle_s == pytest.approx(0.08)


def test_the_simulated_backend_shares_one_rig():
    config = parse_rig_config({"calibration": "c.yaml"})
    scene, clock = plane_scene(), RealTimeClock()
    devices = open_devices(config, scene=scene, clock=clock, rng=0)
    rig = devices.simulated_rig
    assert isinstance(rig, SimulatedRig) and devices.emulated_projector is None
    assert devices.projector is rig.projector and devices.camera is rig.camera
    assert rig.scene is scene and rig.clock is clock
    with pytest.raises(ValueError, match="scene"):
        open_devices(config)
    assert config.pattern_sequence() == PatternSequence()


def test_the_default_rig_is_the_simulated_one_as_the_simulator_builds_it():
    scene = plane_scene()
    devices = open_devices(None, scene=scene, rng=4)
    direct = SimulatedRig(scene, rng=4)
    assert devices.simulated_rig.clock.is_simulated and devices.simulated_rig.clock.now() == 0.0
    np.testing.assert_array_equal(devices.simulated_rig.capture_set().images, direct.capture_set().images)
    assert not open_devices(None, scene=scene, clock="realtime").simulated_rig.clock.is_simulated
    with pytest.raises(ValueError, match="clock: expected a Clock or one of"):
        open_devices(None, scene=scene, clock="wall")
