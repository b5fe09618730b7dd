"""Tests on the real rig (marker ``hardware``); each skips, with the reason, when its device isn't there.

Run them on the lab machine as deploy/HARDWARE_TEST_PLAN.md says::

    FACETRACK_RIG_CONFIG=/etc/facetrack/rig.yaml python -m pytest -m hardware -v

The DLPC350 tests need the LightCrafter 4500 on USB; the capture tests also
need the camera of the rig configuration, wired to TRIG_OUT_1.
"""

import os

import numpy as np
import pytest

from rig.devices import CameraSettings, PatternSequence, TriggerMode

pytestmark = pytest.mark.hardware


@pytest.fixture
def projector():
    hid = pytest.importorskip("hid", reason="hidapi is not installed (a core dependency: pip install -e .)")
    if not hid.enumerate(0x0451, 0x6401):
        pytest.skip("no DLPC350 (USB 0451:6401) found through hidapi")
    from rig.hardware.dlpc350 import DLPC350Projector

    config = _config(required=False)
    kw = {}
    if config is not None and config.projector.backend.value == "dlpc350":
        kw = dict(flash_images=config.projector.flash_images, bit_depth=config.projector.bit_depth,
                  serial=config.projector.serial)
    with DLPC350Projector(**kw) as p:
        yield p


def _config(required=True):
    path = os.environ.get("FACETRACK_RIG_CONFIG")
    if not path:
        if required:
            pytest.skip("FACETRACK_RIG_CONFIG (the rig configuration) is not set")
        return None
    from rig.config import load_rig_config

    return load_rig_config(path)


def test_dlpc350_reports_a_healthy_controller(projector):
    status = projector.status()
    assert status.errors == [], status.summary()
    assert projector.controller.firmware_tag() != ""
    assert projector.controller.images_in_flash() >= 1


def test_dlpc350_takes_the_pattern_sequence_and_reads_it_back(projector):
    patterns = np.zeros((3, 1140, 912), np.uint8)
    projector.configure(patterns, PatternSequence(exposure_us=8333, period_us=10000))
    c = projector.controller
    assert projector.last_validation.ok
    assert c.exposure_period() == (8333, 10000)
    lut = c.read_pattern_lut(3)
    assert [e.pattern_number for e in lut] == [0, 1, 2] and all(e.bit_depth == projector.bit_depth for e in lut)
    assert [e.buffer_swap for e in lut] == [True, False, False] and all(e.insert_black for e in lut)
    assert c.lut_control().n_entries == 3
    projector.start()
    assert projector.status().main.sequencer_running
    projector.stop()
    assert not projector.status().main.sequencer_running


def test_dlpc350_recovers_after_a_usb_reset(projector):
    pytest.importorskip("usb.core", reason="pyusb is not installed")
    projector.configure(np.zeros((3, 1140, 912), np.uint8), PatternSequence())
    projector.recover()
    assert projector.is_connected and projector.status().errors == []


@pytest.mark.slow
def test_triggered_capture_has_no_lost_frames_and_the_projector_period(projector):
    config = _config()
    from rig.hardware.factory import open_devices

    camera = open_devices(config).camera
    try:
        camera.connect()
    except Exception as exc:  # noqa: BLE001
        pytest.skip(f"the rig configuration's camera can't be opened: {exc}")
    seq = config.pattern_sequence()
    with camera:
        projector.configure(np.full((3, 1140, 912), 255, np.uint8), seq)
        camera.configure(CameraSettings(exposure_us=config.camera.exposure_us, trigger_mode=TriggerMode.external))
        camera.start()
        projector.start()
        frames = [camera.read(1.0) for _ in range(60)]
        projector.stop()
        camera.stop()
    indices = [f.trigger_index for f in frames]
    assert indices == list(range(indices[0], indices[0] + 60)), "frames were lost"
    dt = np.diff([f.timestamp for f in frames])
    assert np.median(dt) == pytest.approx(seq.period_us * 1e-6, rel=0.01)
    assert np.all(np.abs(dt - seq.period_us * 1e-6) < 0.1 * seq.period_us * 1e-6), "trigger jitter above 10 %"
