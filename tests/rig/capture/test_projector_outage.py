"""A projector that stops answering mid-capture (the LightCrafter 4500's known hang) is reset, reloaded and resumed.

The DLPC350 driver talks to the emulated controller over the fake HID transport, whose
``stop_answering`` is the hang: no replies, no patterns, no trigger-out pulses until one or more
USB resets (or never). The camera's trigger input is the emulated controller's TRIG_OUT_1, as on
the rig: a hung projector is a missed trigger. Each frame's image says which pattern the projector
showed, so a resumed capture whose trigger indices don't match the patterns would show.
"""

from collections import deque

import numpy as np
import pytest

from rig.capture import CaptureLoop, Outage
from rig.devices import CameraBase, CameraSettings, DeviceTimeout, Frame, PatternSequence, ProjectorLost, TriggerMode
from rig.hardware.dlpc350 import DLPC350Projector
from rig.hardware.dlpc350.emulator import EmulatedDLPC350
from rig.hardware.testing import FakeHidTransport
from rig.patterns import PatternSpec, fringe_patterns, pack_dlpc350

PATTERNS = fringe_patterns(PatternSpec())
SOFTWARE_PROJECTOR = PatternSequence(trigger_mode=TriggerMode.software)
PERIOD_S = 8333e-6


class TriggerOutCamera(CameraBase):
    """A camera wired to the emulated controller's TRIG_OUT_1 (external trigger), or triggered by the host.

    Each frame's image is filled with the LUT index of the pattern shown (255 when the host triggered it
    and no pattern was shown); its timestamp runs on with every exposure, restarts or not.
    """

    size = (8, 6)

    def __init__(self, device: EmulatedDLPC350):
        self.device = device
        device.on_trigger_out.append(self._pulse)
        self._connected = self._running = False
        self._settings = None
        self._frames: deque[Frame] = deque()
        self._count = 0  # trigger pulses since start()
        self._exposures = 0  # ever: the device clock
        self.deaf = False  # the camera's own fault: pulses ignored

    @property
    def is_connected(self):
        return self._connected

    @property
    def is_acquiring(self):
        return self._running

    def connect(self):
        self._connected = True

    def close(self):
        self._running = self._connected = False

    def configure(self, settings=None):
        self._settings = self._checked_settings(settings)

    def start(self):
        self._check_start()
        self._running, self._count = True, 0
        self._frames.clear()

    def stop(self):
        self._running = False

    def _expose(self, value: int):
        if not self._running or self.deaf:
            return
        self._frames.append(Frame(np.full((6, 8), value, np.uint8), self._count, self._exposures * PERIOD_S, 8000.0))
        self._count += 1
        self._exposures += 1

    def _pulse(self, shown):
        if self._settings.trigger_mode is TriggerMode.external:
            self._expose(shown.lut_index)

    def trigger(self):
        self._check_trigger()
        self._expose(self.device.shown[-1].lut_index if self.device.answering and self.device.shown else 255)

    def read(self, timeout_s=1.0):
        self._checked_timeout(timeout_s)
        if not self._frames:
            raise DeviceTimeout(f"camera: no trigger within {timeout_s} s")
        return self._frames.popleft()


def rig(max_resets=2, camera_mode=TriggerMode.external, **loop_options):
    device = EmulatedDLPC350(flash={0: pack_dlpc350(PATTERNS)})
    transport = FakeHidTransport(device)
    projector = DLPC350Projector(transport, timeout_s=0.01, max_resets=max_resets, trigger_in=device.trigger_in,
                                 sleep=lambda s: None)
    camera = TriggerOutCamera(device)
    loop = CaptureLoop(projector, camera, PATTERNS, SOFTWARE_PROJECTOR, CameraSettings(trigger_mode=camera_mode),
                       read_timeout_s=0.01, **loop_options)
    return device, transport, projector, camera, loop


def check_patterns(steps):
    """Every frame shows the pattern its trigger index stands for: the sets after the outage are in step."""
    for step in steps:
        assert int(step.frame.image[0, 0]) == step.frame.trigger_index % 3, step.frame.trigger_index


@pytest.mark.parametrize("hang_after, lost", [(10, 1), (8, 3)])  # mid-set: the rest of it; a whole set: one set
def test_capture_resumes_after_the_projector_stops_answering(hang_after, lost):
    device, transport, projector, camera, loop = rig()
    with loop:
        before = [loop.read() for _ in range(hang_after + 1)]
        transport.stop_answering(resets_needed=1)
        after = [loop.read() for _ in range(12)]
        assert loop.is_running
    assert transport.resets == 1 and projector.recoveries == 1
    (outage,) = loop.outages
    assert isinstance(outage, Outage) and outage.after_index == hang_after and outage.lost_frames == lost
    assert "missed trigger" in outage.cause and loop.outage_frames == lost
    indices = [s.frame.trigger_index for s in before + after]
    resumed = hang_after + 1 + lost
    assert indices == list(range(hang_after + 1)) + list(range(resumed, resumed + 12))  # a gap, never a repeat
    assert resumed % 3 == 0  # the restarted sequence begins a set
    check_patterns(before + after)
    st = loop.stats
    assert st.dropped == lost and st.pattern_mismatch == 0 and st.duplicated == 0
    assert st.incomplete_sets == 1  # the interrupted (or the skipped) set is dropped, and said so
    timestamps = [s.frame.timestamp for s in before + after]
    assert timestamps == sorted(timestamps)
    # the emulated controller was reloaded and showed the patterns in order again
    assert device.validated and [s.lut_index for s in device.shown[-12:]] == [0, 1, 2] * 4


def test_a_projector_that_needs_two_resets_comes_back_on_the_second():
    device, transport, projector, camera, loop = rig(max_resets=2)
    with loop:
        [loop.read() for _ in range(4)]
        transport.stop_answering(resets_needed=2)
        steps = [loop.read() for _ in range(6)]
    assert transport.resets == 2 and projector.recoveries == 1 and len(loop.outages) == 1
    check_patterns(steps)


def test_a_projector_that_does_not_come_back_is_a_clear_error():
    device, transport, projector, camera, loop = rig(max_resets=2)
    loop.start()
    [loop.read() for _ in range(5)]
    transport.stop_answering(resets_needed=None)
    with pytest.raises(ProjectorLost, match=r"a missed trigger .* after trigger index 4: .*did not come back after 2 "
                                            r"USB port resets .*Power-cycle the projector"):
        loop.read()
    assert transport.resets == 2
    loop.stop()  # closes what it can, no second error
    assert not loop.is_running and not projector.is_connected and not camera.is_acquiring


def test_a_camera_that_stops_while_the_projector_answers_is_the_cameras_timeout():
    device, transport, projector, camera, loop = rig()
    with loop:
        loop.read()
        camera.deaf = True
        with pytest.raises(DeviceTimeout, match="camera: no trigger"):
            loop.read()
    assert transport.resets == 0 and projector.recoveries == 0 and loop.outages == []


def test_without_recovery_a_missed_trigger_ends_the_capture():
    device, transport, projector, camera, loop = rig(recover_projector=False)
    with loop:
        loop.read()
        transport.stop_answering()
        with pytest.raises(DeviceTimeout):
            loop.read()
        assert projector.recoveries == 0 and loop.outages == []
    assert projector.recoveries == 1  # stopping it still times out, and the driver resets it to stop it


def test_a_software_triggered_camera_is_watched_by_status_queries():
    """A camera the host triggers can't miss the projector's trigger: the loop asks the projector itself."""
    device, transport, projector, camera, loop = rig(camera_mode=TriggerMode.software, projector_check_s=1e-9)
    with loop:
        before = [loop.read() for _ in range(5)]
        transport.stop_answering()
        after = [loop.read() for _ in range(6)]
    (outage,) = loop.outages
    assert "status query" in outage.cause and outage.after_index == 4 and outage.lost_frames == 1
    assert [s.frame.trigger_index for s in after] == list(range(6, 12))
    check_patterns(before + after)
