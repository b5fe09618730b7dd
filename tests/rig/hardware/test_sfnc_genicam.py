"""SFNC settings on a GenApi node map, and the harvesters backend on a stand-in for harvesters."""

import math

import numpy as np
import pytest

from rig.devices import Camera, CameraSettings, DeviceError, DeviceTimeout, TriggerMode
from rig.hardware.errors import DeviceNotFound
from rig.hardware.genicam import GenICamCamera
from rig.hardware.sfnc import FrameCounter, GenApiFeatures, apply_sfnc, to_uint8
from tests.rig.hardware import genapi_fakes as fake


def test_external_trigger_settings():
    nm = fake.sfnc_nodemap()
    apply_sfnc(GenApiFeatures(nm), CameraSettings(exposure_us=4000, gain=4.0, trigger_mode=TriggerMode.external),
               pixel_format="Mono8", trigger_source="Line3", trigger_activation="FallingEdge")
    n = nm.nodes
    assert n["PixelFormat"].value == "Mono8" and n["AcquisitionMode"].value == "Continuous"
    assert nm.trigger_modes == {"FrameBurstStart": "Off", "FrameStart": "On"}  # only frame starts wait
    assert n["TriggerSelector"].value == "FrameStart"
    assert n["TriggerSource"].value == "Line3" and n["TriggerActivation"].value == "FallingEdge"
    assert n["ExposureAuto"].value == "Off" and n["ExposureTime"].value == 4000.0
    assert n["GainAuto"].value == "Off" and n["Gain"].value == pytest.approx(20 * math.log10(4.0))  # 12.04 dB
    assert n["AcquisitionFrameRateEnable"].value is False  # untouched when triggered


def test_software_and_internal_modes():
    nm = fake.sfnc_nodemap()
    apply_sfnc(GenApiFeatures(nm), CameraSettings(trigger_mode=TriggerMode.software))
    assert nm.trigger_modes["FrameStart"] == "On" and nm.nodes["TriggerSource"].value == "Software"
    apply_sfnc(GenApiFeatures(nm), CameraSettings(trigger_mode=TriggerMode.internal, frame_period_us=8000))
    assert nm.trigger_modes["FrameStart"] == "Off"
    assert nm.nodes["AcquisitionFrameRateEnable"].value is True
    assert nm.nodes["AcquisitionFrameRate"].value == pytest.approx(125.0)


def test_errors_name_the_feature_the_offer_and_the_request():
    with pytest.raises(DeviceError, match=r"TriggerSource: expected one of \['Software', 'Line1', 'Line3'\], "
                                          r"got 'Line2'"):  # Line2 exists but isn't available
        apply_sfnc(GenApiFeatures(fake.sfnc_nodemap()), CameraSettings(), trigger_source="Line2")
    with pytest.raises(DeviceError, match=r"ExposureTime: expected 20\.\.1e\+06 µs, got 2e\+06"):
        apply_sfnc(GenApiFeatures(fake.sfnc_nodemap()), CameraSettings(exposure_us=2e6))
    with pytest.raises(DeviceError, match=r"Gain: expected 0\.\.24 dB, got 30"):
        apply_sfnc(GenApiFeatures(fake.sfnc_nodemap()), CameraSettings(gain=31.7))
    nm = fake.sfnc_nodemap()
    del nm.nodes["ExposureTime"]
    with pytest.raises(DeviceError, match=r"none of the features \['ExposureTime', 'ExposureTimeAbs'\]"):
        apply_sfnc(GenApiFeatures(nm), CameraSettings())
    with pytest.raises(DeviceError, match=r"PixelFormat: expected one of .*got 'Mono16'"):
        apply_sfnc(GenApiFeatures(fake.sfnc_nodemap()), CameraSettings(), pixel_format="Mono16")


def test_older_gige_names_are_used_when_the_sfnc_ones_are_missing():
    nm = fake.sfnc_nodemap()
    del nm.nodes["ExposureTime"]
    nm.nodes["ExposureTimeAbs"] = fake.Node(100.0, lo=10.0, hi=1e6)
    apply_sfnc(GenApiFeatures(nm), CameraSettings(exposure_us=6000))
    assert nm.nodes["ExposureTimeAbs"].value == 6000.0


def test_deep_pixel_formats_are_shifted_to_8_bits():
    a = np.array([[4095, 2048, 16]], np.uint16)
    np.testing.assert_array_equal(to_uint8(a, "Mono12"), [[255, 128, 1]])
    out = to_uint8(np.array([[7]], np.uint8), "Mono8")
    assert out.dtype == np.uint8 and out[0, 0] == 7


def test_frame_counter_gaps_and_wraparound():
    c = FrameCounter(modulus=65535)
    assert [c.index(i) for i in (65533, 65534, 1, 3)] == [0, 1, 3, 5]  # 65535 is lost, then 2
    c.reset()
    assert [c.index(None), c.index(None, skipped=2), c.index(None)] == [0, 3, 4]


def make_camera(frames, producer, serial=None):
    nm = fake.sfnc_nodemap()
    acquirer = fake.ImageAcquirer(nm, frames)
    harvester = fake.Harvester([fake.DeviceInfo("22334455")], acquirer)
    return GenICamCamera(producer, serial, pixel_format="Mono12", harvester=lambda: harvester,
                         clock=lambda: 5.0), harvester, acquirer


@pytest.fixture
def cti(tmp_path):
    p = tmp_path / "ProducerU3V.cti"
    p.write_bytes(b"\x7fELF")
    return p


def test_genicam_camera_reads_frames_with_ids_and_timestamps(cti):
    fs = fake.frames(4, ids=[10, 11, 13, 14])  # frame 12 was lost in transfer
    camera, harvester, acquirer = make_camera(fs, cti)
    with camera:
        assert isinstance(camera, Camera) and camera.size == (640, 480) and camera.serial == "22334455"
        camera.configure(CameraSettings(exposure_us=3000, trigger_mode=TriggerMode.external))
        camera.start()
        got = [camera.read(0.5) for _ in range(4)]
        with pytest.raises(DeviceTimeout, match="no frame within 0.5 s"):
            camera.read(0.5)
    assert harvester.files == [str(cti)] and harvester.updated and harvester.was_reset and acquirer.destroyed
    assert [f.trigger_index for f in got] == [0, 1, 3, 4]
    assert [f.timestamp for f in got] == pytest.approx([1.0 + 0.008333 * i for i in range(4)])
    for f, (image, _, _) in zip(got, fs):
        np.testing.assert_array_equal(f.image, (image >> 4).astype(np.uint8))
        assert f.exposure_us == 3000.0 and not f.image.flags.writeable


def test_genicam_camera_software_trigger(cti):
    camera, _, acquirer = make_camera(fake.frames(1), cti)
    with camera:
        camera.configure(CameraSettings(trigger_mode=TriggerMode.software))
        with pytest.raises(DeviceError, match="needs a started camera"):
            camera.trigger()
        camera.start()
        camera.trigger()
        assert acquirer.software_triggers == 1
        camera.stop()
        camera.configure(CameraSettings(trigger_mode=TriggerMode.external))
        camera.start()
        with pytest.raises(DeviceError, match="external mode"):
            camera.trigger()


def test_genicam_missing_camera_and_producer(cti, tmp_path):
    camera, harvester, _ = make_camera([], cti, serial="99")
    with pytest.raises(DeviceNotFound, match=r"genicam camera 99: not found through ProducerU3V\.cti "
                                             r"\(cameras it sees: acA640-750um 22334455\)"):
        camera.connect()
    assert harvester.was_reset and not camera.is_connected
    with pytest.raises(DeviceNotFound, match=r"GenTL producer .*absent\.cti not found.*gentl_producer"):
        GenICamCamera(tmp_path / "absent.cti").connect()


def test_genicam_without_a_timestamp_uses_the_host_clock(cti):
    camera, _, _ = make_camera([(np.zeros((2, 2), np.uint16), 0, 0)], cti)
    with camera:
        camera.configure(CameraSettings(exposure_us=2000, trigger_mode=TriggerMode.external))
        camera.start()
        assert camera.read(0.1).timestamp == pytest.approx(5.0 - 0.002)
