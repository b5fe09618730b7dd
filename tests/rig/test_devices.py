"""The device interface: validated settings and the frame record."""

import dataclasses

import numpy as np
import pytest
from pydantic import ValidationError

from rig.devices import CameraSettings, ContextDevice, Frame, PatternSequence, TriggerMode


def test_pattern_sequence_defaults_fit_the_dlpc350_at_120_hz():
    seq = PatternSequence()
    assert seq.period_us == 8333 and seq.exposure_us <= seq.period_us
    assert seq.trigger_mode is TriggerMode.internal and seq.repeat


def test_pattern_sequence_refuses_an_exposure_longer_than_the_period():
    with pytest.raises(ValidationError, match="exposure_us"):
        PatternSequence(exposure_us=9000, period_us=8333)
    with pytest.raises(ValidationError, match="trigger_mode"):
        PatternSequence(trigger_mode="external")
    with pytest.raises(ValidationError):
        PatternSequence(period_us=0)


def test_camera_settings_are_bounded_and_take_the_enum_by_name():
    s = CameraSettings(trigger_mode="software", exposure_us=2500)
    assert s.trigger_mode is TriggerMode.software and s.exposure_us == 2500.0
    with pytest.raises(ValidationError, match="exposure_us"):
        CameraSettings(exposure_us=-1)
    with pytest.raises(ValidationError, match="gain"):
        CameraSettings(gain=0.0)
    with pytest.raises(ValidationError, match="trigger_mode"):
        CameraSettings(trigger_mode="hardware")
    with pytest.raises(ValidationError):
        CameraSettings(exposur_us=1000)  # a misspelt field is an error, not ignored


def test_frame_is_immutable():
    f = Frame(image=np.zeros((2, 2), np.uint8), trigger_index=3, timestamp=0.1, exposure_us=8000.0, pattern_index=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.trigger_index = 4
    assert Frame(image=f.image, trigger_index=0, timestamp=0.0, exposure_us=1.0).pattern_index == -1


def test_context_device_closes_even_when_the_body_raises():
    events = []

    class Dummy(ContextDevice):
        def connect(self):
            events.append("connect")

        def close(self):
            events.append("close")

    with pytest.raises(KeyError):
        with Dummy():
            raise KeyError("boom")
    assert events == ["connect", "close"]
