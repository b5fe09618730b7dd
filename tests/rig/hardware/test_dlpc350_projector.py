"""DLPC350Projector against the emulated controller: what it sends, what the DMD then shows, and faults."""

import numpy as np
import pytest

from rig.devices import DeviceError, DeviceTimeout, PatternSequence, TriggerMode
from rig.hardware.dlpc350 import (
    Commands,
    DLPC350CommandError,
    DLPC350Projector,
    PatternSource,
    TriggerOutput,
    encode_request,
)
from rig.hardware.dlpc350.emulator import EmulatedDLPC350
from rig.hardware.errors import DeviceNotFound
from rig.hardware.testing import FakeHidTransport
from rig.patterns import PatternSpec, fringe_patterns, pack_dlpc350

PATTERNS = fringe_patterns(PatternSpec())  # (3, 1140, 912) uint8


def no_sleep(_s):
    pass


def h(text):
    return bytes.fromhex(text)


class FakeVideo:
    """A VideoOutput that hands the frame to the emulated controller's video port."""

    frame_period_us = 1e6 / 60

    def __init__(self, device):
        self.device, self.frames = device, []

    def show(self, frame):
        self.frames.append(np.array(frame))
        self.device.video_frame = np.array(frame)


def rig(source="flash", **kw):
    device = EmulatedDLPC350(flash={0: pack_dlpc350(PATTERNS)}, validation_polls=kw.pop("validation_polls", 2))
    transport = FakeHidTransport(device)
    video = FakeVideo(device) if source == "video" else None
    projector = DLPC350Projector(transport, source=PatternSource(source), video_output=video, sleep=no_sleep, **kw)
    return device, transport, projector


def writes(device):
    return [(code, data) for kind, code, data in device.log if kind == "write"]


def test_configure_sends_the_pattern_mode_setup_in_order():
    device, _, projector = rig()
    with projector:
        device.log.clear()
        projector.configure(PATTERNS, PatternSequence(exposure_us=8333, period_us=8333, repeat=True))
    C = Commands
    assert writes(device)[:17] == [
        (C.PATTERN_START_STOP.code, h("00")),                        # stop
        (C.DISPLAY_MODE.code, h("01")),                              # pattern display mode
        (C.PATTERN_SOURCE.code, h("03")),                            # from flash
        (C.LUT_CONTROL.code, h("02 01 02 00")),                      # 3 entries, repeat, TRIG_OUT_2 per 3, 1 image
        (C.PATTERN_TRIGGER_MODE.code, h("01")),                      # internal/external trigger mode
        (C.EXPOSURE_FRAME_PERIOD.code, h("8D 20 00 00 8D 20 00 00")),  # 8333 µs, 8333 µs
        (C.MAILBOX_CONTROL.code, h("01")), (C.MAILBOX_ADDRESS.code, h("00")), (C.MAILBOX_DATA.code, h("00")),
        (C.MAILBOX_CONTROL.code, h("00")),                           # image LUT: flash image 0
        (C.MAILBOX_CONTROL.code, h("02")), (C.MAILBOX_ADDRESS.code, h("00")),
        # internal trigger, 8 bits, white (7 << 12), buffer swap (1 << 18) on the first: G, R, B planes 0, 1, 2
        (C.MAILBOX_DATA.code, h("00 78 04" "04 78 00" "08 78 00")),
        (C.MAILBOX_CONTROL.code, h("00")),
        (C.TRIGGER_OUT1.code, h("00 BB BB")), (C.TRIGGER_OUT2.code, h("00 BB")),
        (C.LUT_VALIDATE.code, h("00")),
    ]
    # polled until the controller stopped reporting busy (2 busy polls + the result)
    assert [k for k, code, _ in device.log if code == C.LUT_VALIDATE.code] == ["write", "read", "read", "read"]
    assert projector.last_validation.ok


def test_the_dmd_shows_the_three_patterns_in_order_with_a_trigger_each():
    device, _, projector = rig()
    pulses = []
    device.on_trigger_out.append(pulses.append)
    with projector:
        projector.configure(PATTERNS, PatternSequence())
        projector.start()
        shown = device.advance(6)
    assert [s.lut_index for s in shown] == [0, 1, 2, 0, 1, 2] and len(pulses) == 6
    for s in shown:
        np.testing.assert_array_equal(np.rint(device.displayed_image(s) * 255), PATTERNS[s.lut_index])


def test_black_fill_when_the_exposure_is_shorter_than_the_period():
    device, _, projector = rig()
    with projector:
        projector.configure(PATTERNS, PatternSequence(exposure_us=8333, period_us=10000))
    lut = dict(writes(device))[Commands.MAILBOX_DATA.code]
    assert lut == h("00 78 06" "04 78 02" "08 78 02")  # + insert black, 1 << 17


def test_seven_bit_patterns_use_the_upper_seven_planes():
    spec = PatternSpec(bit_depth=7)
    patterns = fringe_patterns(spec)
    device = EmulatedDLPC350(flash={3: pack_dlpc350(patterns)})
    with DLPC350Projector(FakeHidTransport(device), flash_images=(3,), bit_depth=7, sleep=no_sleep) as projector:
        projector.configure(patterns, PatternSequence(exposure_us=4500, period_us=4500))
        projector.start()
        shown = device.advance(3)
    assert [s.image_index for s in shown] == [3, 3, 3]
    levels = np.rint(patterns / 255 * 127)
    for s in shown:
        np.testing.assert_array_equal(np.rint(device.displayed_image(s) * 127), levels[s.lut_index])


def test_video_source_shows_the_packed_frame_and_follows_vsync():
    patterns = fringe_patterns(PatternSpec(bit_depth=7))  # three 7-bit patterns fit one 60 Hz frame
    device, _, projector = rig("video", bit_depth=7)
    with projector:
        projector.configure(patterns, PatternSequence(exposure_us=5000, period_us=5500))
        projector.start()
        shown = device.advance(3)
    np.testing.assert_array_equal(projector.video_output.frames[-1], pack_dlpc350(patterns))
    w = dict(writes(device))
    assert w[Commands.INPUT_SOURCE.code] == h("08")  # parallel port, 24 bits
    assert w[Commands.PATTERN_SOURCE.code] == h("00") and w[Commands.PATTERN_TRIGGER_MODE.code] == h("00")
    # VSYNC starts the frame (external positive, 1) and swaps the buffer; the others continue (3);
    # 7 bits (7 << 8), white, black fill (1 << 17)
    assert w[Commands.MAILBOX_DATA.code] == h("01 77 06" "07 77 02" "0B 77 02")
    assert h("01") not in [d for c, d in writes(device) if c == Commands.MAILBOX_CONTROL.code]  # no image LUT
    levels = np.rint(patterns / 255 * 127)
    for s in shown:
        np.testing.assert_array_equal(np.rint(device.displayed_image(s) * 127), levels[s.lut_index])


def test_video_source_refuses_patterns_that_do_not_fit_a_frame():
    _, _, projector = rig("video")
    with projector, pytest.raises(ValueError, match=r"period_us: 3 patterns of 8333 µs don't fit one video frame"):
        projector.configure(PATTERNS, PatternSequence())


def test_software_triggers_come_in_on_trig_in_1():
    device = EmulatedDLPC350(flash={0: pack_dlpc350(PATTERNS), 1: pack_dlpc350(PATTERNS[::-1].copy())})
    projector = DLPC350Projector(FakeHidTransport(device), flash_images=(0, 1), trigger_in=lambda: device.trigger_in(),
                                 sleep=no_sleep)
    six = np.concatenate([PATTERNS, PATTERNS[::-1]])
    with projector:
        projector.configure(six, PatternSequence(trigger_mode=TriggerMode.software, repeat=False))
        projector.start()
        assert device.shown == []  # armed, waiting for TRIG_IN_1
        for _ in range(6):
            projector.trigger()
    w = dict(writes(device))
    assert w[Commands.LUT_CONTROL.code] == h("05 00 05 01")  # 6 entries, once, 2 images
    assert w[Commands.MAILBOX_DATA.code] == h("01 78 04" "05 78 00" "09 78 00" "01 78 04" "05 78 00" "09 78 00")
    image_lut = [d for c, d in writes(device) if c == Commands.MAILBOX_DATA.code][0]
    assert image_lut == h("01 00")  # two images are sent in reverse, as TI's SendImageLut does
    assert [s.image_index for s in device.shown] == [0, 0, 0, 1, 1, 1]
    for k, s in enumerate(device.shown):
        np.testing.assert_array_equal(np.rint(device.displayed_image(s) * 255), six[k])


def test_software_trigger_mode_needs_a_trig_in_driver():
    _, _, projector = rig()
    with projector, pytest.raises(ValueError, match="trigger_in callable"):
        projector.configure(PATTERNS, PatternSequence(trigger_mode=TriggerMode.software))


def test_timing_the_dlpc350_cannot_show_is_refused_before_anything_is_sent():
    device, _, projector = rig()
    with projector:
        n = len(device.log)
        with pytest.raises(ValueError, match=r"exposure_us: the DLPC350 shows 8-bit patterns for at least 8333 µs"):
            projector.configure(PATTERNS, PatternSequence(exposure_us=5000, period_us=8333))
        with pytest.raises(ValueError, match=r"exposure_us: expected equal to period_us \(8500\) or at most"):
            projector.configure(PATTERNS, PatternSequence(exposure_us=8400, period_us=8500))
        with pytest.raises(ValueError, match=r"patterns: expected \(N, 1140, 912\) uint8 with 1 <= N <= 3"):
            projector.configure(np.zeros((4, 1140, 912), np.uint8), PatternSequence())
        assert len(device.log) == n


def test_validation_errors_are_decoded():
    device, _, projector = rig()
    device.validation_override = 0x09
    with projector, pytest.raises(DeviceError, match=r"rejected the pattern sequence: the exposure or frame period "
                                                     r"settings are invalid; post vector not inserted.*0x09"):
        projector.configure(PATTERNS, PatternSequence())


def test_validation_that_never_finishes_times_out():
    device, _, projector = rig(validation_polls=10**6, validation_timeout_s=0.05)
    with projector, pytest.raises(DeviceTimeout, match="validation still busy"):
        projector.configure(PATTERNS, PatternSequence())


def test_the_controller_refusing_a_command_names_it():
    device, _, projector = rig()
    with projector:
        projector.configure(PATTERNS, PatternSequence())
        projector.start()
        # the host must stop the sequence before changing it; the controller refuses otherwise
        with pytest.raises(DLPC350CommandError, match=r"pattern trigger mode \(0x1A 0x23\)"):
            projector.controller.set_trigger_mode(0)


def test_state_errors_like_the_simulated_projector():
    _, _, projector = rig()
    with pytest.raises(DeviceError, match="connect"):
        projector.configure(PATTERNS, PatternSequence())
    with projector:
        with pytest.raises(DeviceError, match="before configure"):
            projector.start()
        projector.configure(PATTERNS, PatternSequence())
        projector.start()
        with pytest.raises(DeviceError, match="already running"):
            projector.start()
        with pytest.raises(DeviceError, match="while running"):
            projector.configure(PATTERNS, PatternSequence())
        with pytest.raises(DeviceError, match="internal mode"):
            projector.trigger()
        projector.pause()
        projector.start()
    assert not projector.is_connected


def test_close_stops_a_running_sequence():
    device, _, projector = rig()
    with projector:
        projector.configure(PATTERNS, PatternSequence())
        projector.start()
        assert device.main_status & 0x02
    assert device.sequence_state == 0 and not device.main_status & 0x02


def test_connect_wakes_the_projector_from_standby():
    device, _, projector = rig()
    device.standby = True
    with projector:
        assert not device.standby
    assert (Commands.POWER_CONTROL.code, h("00")) in writes(device)


def test_connect_refuses_a_controller_reporting_errors():
    device, _, projector = rig()
    device.hardware_status = 0x01 | 0x80
    with pytest.raises(DeviceError, match="sequencer error.*power-cycle"):
        projector.connect()
    assert not projector.is_connected


def test_a_projector_that_stopped_answering_is_reset_and_reloaded():
    device, transport, projector = rig(timeout_s=0.01)
    with projector:
        projector.configure(PATTERNS, PatternSequence())
        projector.start()
        device.stop_answering()
        projector.stop()  # times out, resets the USB port, reconnects, reloads, then stops
        assert transport.resets == 1 and projector.recoveries == 1
        assert device.display_mode == 1 and device.lut_control.n_entries == 3 and device.validated
        projector.start()
        assert [s.lut_index for s in device.advance(3)] == [0, 1, 2]


def test_without_auto_recovery_the_timeout_says_how_to_reset():
    device, transport, projector = rig(timeout_s=0.01, auto_recover=False)
    with projector:
        projector.configure(PATTERNS, PatternSequence())
        device.stop_answering()
        with pytest.raises(DeviceTimeout, match="rig devices --reset-projector"):
            projector.start()
        assert transport.resets == 0
        device.answering = True


def test_an_unplugged_projector_is_reported_and_reconnects_when_replugged():
    device, transport, projector = rig()
    projector.connect()
    projector.configure(PATTERNS, PatternSequence())
    transport.unplug()
    with pytest.raises(DeviceError, match="needs a connected projector"):
        projector.start()
    with pytest.raises(DeviceNotFound, match="not found"):
        projector.connect()
    transport.replug()
    projector.connect()
    projector.configure(PATTERNS, PatternSequence())
    projector.start()
    assert device.main_status & 0x02
    projector.close()


def test_trigger_outputs_are_configured():
    device, _, projector = rig(trigger_out1=TriggerOutput(inverted=True, rising_delay_us=-1.072),
                               trigger_out2=TriggerOutput(rising_delay_us=0.2144))
    with projector:
        projector.configure(PATTERNS, PatternSequence())
    assert device.trigger_out1 == h("01 B1 BB") and device.trigger_out2 == h("00 BD")
    assert projector.controller.trigger_output(1) == TriggerOutput(inverted=True, rising_delay_us=-10 * 0.1072)


def test_status_readout_through_the_projector():
    device, _, projector = rig()
    with projector:
        s = projector.status()
        assert s.hardware.initialized and s.system.memory_test_passed and not s.main.sequencer_running
        assert "sequencer stopped" in s.summary()
        assert projector.controller.firmware_tag() == "LCR4500 emulated"


def test_emulator_answers_with_the_request_sequence_byte():
    device = EmulatedDLPC350()
    (req,) = encode_request(Commands.MAIN_STATUS, read=True, sequence=0x5A)
    (reply,) = device.handle(req[1:])
    assert reply[:5] == h("C0 5A 01 00 00")
