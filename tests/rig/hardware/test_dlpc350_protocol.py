"""DLPC350 USB HID protocol, byte by byte.

Expected bytes are written out by hand from the protocol descriptions, not
computed by the code under test:

- TI's USB transaction examples (DLPC900 Programmer's Guide DLPU018, tables
  1-5 to 1-7; the same HID protocol as DLPU010 section 1.2): read request
  ``00 C0 11 02 00 00 11``, its reply ``C0 11 06 00 FF 01 FF 01 FF 01``, write
  ``00 00 12 08 00 00 11 FF 01 FF 01 FF 01``;
- DLPU010's flags byte (bit 7 read, bit 6 reply wanted, bit 5 error), the
  little-endian length and the command word CMD2 << 8 | CMD3 sent LSB first;
- DLPU010's command table (CMD2, CMD3) and parameter layouts, as TI's
  dlpc350_api.cpp packs them;
- a pattern LUT entry from TI's E2E forum (``00 71 06``: internal trigger,
  pattern 0, 1 bit, white, black fill, buffer swap).
"""

import pytest

from rig.devices import DeviceTimeout
from rig.hardware.dlpc350 import (
    DLPC350,
    Command,
    Commands,
    DLPC350CommandError,
    DLPC350ProtocolError,
    HardwareStatus,
    HidapiTransport,
    Leds,
    LutControl,
    LutTrigger,
    MainStatus,
    PatternLutEntry,
    PatternSource,
    SequenceAction,
    SystemStatus,
    TriggerOutput,
    ValidationResult,
    decode_reply_header,
    encode_request,
)
from rig.hardware.errors import DeviceDisconnected, DeviceNotFound, DevicePermissionError
from rig.hardware.testing import FakeHidTransport
from rig.hardware.usb import NodeAccess

CURTAIN = Command("curtain color (DLPC900 example)", 0x11, 0x00)


def h(text: str) -> bytes:
    return bytes.fromhex(text)


def report(text: str) -> bytes:
    """A 65-byte output report: the given leading bytes, zero-padded."""
    return h(text).ljust(65, b"\x00")


def no_sleep(_s):
    pass


# ---------------------------------------------------------------- packets


def test_read_request_matches_the_guides_example():
    assert encode_request(CURTAIN, read=True, sequence=0x11) == [report("00 C0 11 02 00 00 11")]


def test_write_request_matches_the_guides_example():
    (r,) = encode_request(CURTAIN, h("FF 01 FF 01 FF 01"), read=False, reply=False, sequence=0x12)
    assert r == report("00 00 12 08 00 00 11 FF 01 FF 01 FF 01")
    assert len(r) == 65


def test_reply_header_of_the_guides_example():
    assert decode_reply_header(h("C0 11 06 00 FF 01 FF 01 FF 01").ljust(64, b"\0")) == (0xC0, 0x11, 6)


def test_dlpc350_commands_go_cmd3_then_cmd2():
    (r,) = encode_request(Commands.DISPLAY_MODE, b"\x01", read=False, reply=True, sequence=5)
    assert r == report("00 40 05 03 00 1B 1A 01")
    (r,) = encode_request(Commands.HARDWARE_STATUS, read=True, sequence=0)
    assert r == report("00 C0 00 02 00 0A 1A")


@pytest.mark.parametrize("command, cmd2, cmd3", [
    (Commands.DISPLAY_MODE, 0x1A, 0x1B), (Commands.LUT_CONTROL, 0x1A, 0x31), (Commands.MAILBOX_DATA, 0x1A, 0x34),
    (Commands.LUT_VALIDATE, 0x1A, 0x1A), (Commands.PATTERN_START_STOP, 0x1A, 0x24),
    (Commands.TRIGGER_OUT1, 0x1A, 0x1D), (Commands.TRIGGER_OUT2, 0x1A, 0x1E),
    (Commands.PATTERN_TRIGGER_MODE, 0x1A, 0x23), (Commands.PATTERN_SOURCE, 0x1A, 0x22),
    (Commands.EXPOSURE_FRAME_PERIOD, 0x1A, 0x29), (Commands.HARDWARE_STATUS, 0x1A, 0x0A),
    (Commands.SYSTEM_STATUS, 0x1A, 0x0B), (Commands.MAIN_STATUS, 0x1A, 0x0C), (Commands.POWER_CONTROL, 0x02, 0x00),
    (Commands.MAILBOX_CONTROL, 0x1A, 0x33), (Commands.MAILBOX_ADDRESS, 0x1A, 0x32),
    (Commands.INPUT_SOURCE, 0x1A, 0x00), (Commands.SOFTWARE_RESET, 0x08, 0x02),
])
def test_command_table_matches_the_guide(command, cmd2, cmd3):
    assert (command.cmd2, command.cmd3) == (cmd2, cmd3)
    (r,) = encode_request(command, read=True)
    assert r[5:7] == bytes([cmd3, cmd2])


def test_a_long_payload_continues_in_raw_reports():
    data = bytes(range(72))  # a 24-entry pattern LUT
    reports = encode_request(Commands.MAILBOX_DATA, data, read=False, reply=True, sequence=9)
    assert len(reports) == 2
    assert reports[0][:7] == h("00 40 09 4A 00 34 1A")  # length 74 = 2 command bytes + 72 data bytes
    assert reports[0][7:65] == data[:58]
    assert reports[1] == (b"\x00" + data[58:]).ljust(65, b"\x00")


def test_exactly_one_report_holds_sixty_payload_bytes():
    assert len(encode_request(Commands.MAILBOX_DATA, bytes(58), read=False)) == 1
    assert len(encode_request(Commands.MAILBOX_DATA, bytes(59), read=False)) == 2


def test_request_arguments_are_checked():
    with pytest.raises(ValueError, match="sequence"):
        encode_request(Commands.MAIN_STATUS, read=True, sequence=256)


# ---------------------------------------------------------------- parameters


def test_lut_entry_matches_tis_forum_example():
    e = PatternLutEntry(LutTrigger.internal, pattern_number=0, bit_depth=1, leds=Leds.white, insert_black=True,
                        buffer_swap=True)
    assert e.to_bytes() == h("00 71 06")
    assert PatternLutEntry.from_bytes(h("00 71 06")) == e


def test_lut_entry_bits():
    # 8-bit red plane (pattern 1), TRIG_IN_1 rising edge, blue LED, inverted, shared trigger out:
    # 1 | 1<<2 | 8<<8 | 4<<12 | 1<<16 | 1<<19 = 0x094805
    e = PatternLutEntry(LutTrigger.external_positive, 1, 8, Leds.blue, invert=True, trigger_out_previous=True)
    assert e.to_bytes() == h("05 48 09")
    with pytest.raises(ValueError, match="bit_depth"):
        PatternLutEntry(LutTrigger.internal, 0, 9)
    with pytest.raises(ValueError, match="pattern_number"):
        PatternLutEntry(LutTrigger.internal, 64, 8)


def test_trigger_output_delays_in_107_ns_steps():
    assert TriggerOutput().to_bytes(1) == h("00 BB BB")
    assert TriggerOutput().to_bytes(2) == h("00 BB")
    assert TriggerOutput(inverted=True, rising_delay_us=-20.05, falling_delay_us=2.787).to_bytes(1) == h("01 00 D5")
    assert TriggerOutput(rising_delay_us=1.072).to_bytes(2) == h("00 C5")  # 10 steps later
    with pytest.raises(ValueError, match="rising_delay_us"):
        TriggerOutput(rising_delay_us=3.0)


def test_lut_control_counts_are_sent_minus_one():
    assert LutControl(3, True, 3, 1).to_bytes() == h("02 01 02 00")
    assert LutControl.from_bytes(h("7F 00 FF 3F")) == LutControl(128, False, 256, 64)
    with pytest.raises(ValueError, match="n_entries"):
        LutControl(0, True, 1, 1)


def test_status_bits_decode():
    hw = HardwareStatus(0b1100_1101)
    assert hw.initialized and not hw.incompatible_controller_or_dmd and hw.dmd_reset_controller_error
    assert hw.forced_swap_error and hw.sequencer_abort and hw.sequencer_error
    assert len(hw.errors) == 4 and "forced swap error" in hw.errors
    assert HardwareStatus(0x01).errors == []
    assert HardwareStatus(0x00).errors == ["internal initialization error"]
    assert SystemStatus(0x00).errors == ["internal memory test failed"] and SystemStatus(0x01).errors == []
    m = MainStatus(0b0000_1010)
    assert m.sequencer_running and m.gamma_correction and not m.dmd_parked and not m.buffer_frozen
    v = ValidationResult(0b0001_1001)
    assert not v.ok and len(v.problems) == 3 and "230 µs" in v.problems[2]
    assert ValidationResult(0).ok


# ---------------------------------------------------------------- transactions


def test_write_then_ack_then_read():
    t = FakeHidTransport()
    t.open()
    c = DLPC350(t, sleep=no_sleep)
    t.queue_reply(h("40 00 00 00"))  # acknowledgement of the write, sequence 0
    c.pattern_display(SequenceAction.start)
    t.queue_reply(h("C0 01 01 00 02"))  # reply to the read, sequence 1: sequencer running
    assert c.main_status().sequencer_running
    assert t.written == [report("00 40 00 03 00 24 1A 02"), report("00 C0 01 02 00 0C 1A")]


def test_each_request_gets_the_next_sequence_byte_and_it_wraps():
    t = FakeHidTransport()
    t.open()
    c = DLPC350(t, sleep=no_sleep)
    for seq in list(range(250, 256)) + [0, 1]:
        c._sequence = seq
        t.queue_reply(bytes([0xC0, seq, 1, 0, 0x01]))
        c.hardware_status()
        assert t.written[-1][2] == seq


def test_reply_with_the_error_flag_raises_naming_the_command():
    t = FakeHidTransport()
    t.open()
    c = DLPC350(t, sleep=no_sleep)
    t.queue_reply(h("60 00 00 00"))  # 0x40 | error bit 5
    with pytest.raises(DLPC350CommandError, match=r"display mode selection \(0x1A 0x1B\).*error flag") as info:
        c.write(Commands.DISPLAY_MODE, b"\x05")
    assert info.value.command == Commands.DISPLAY_MODE
    t.queue_reply(h("E0 01 00 00"))  # a read refused
    with pytest.raises(DLPC350CommandError, match="read of main status"):
        c.main_status()


def test_no_reply_is_a_timeout_that_says_what_to_do():
    t = FakeHidTransport()
    t.open()
    c = DLPC350(t, timeout_s=0.05, sleep=no_sleep)
    with pytest.raises(DeviceTimeout, match=r"main status.*0\.05 s.*rig devices --reset-projector"):
        c.main_status()


def test_a_late_reply_to_an_earlier_request_is_skipped():
    t = FakeHidTransport()
    t.open()
    c = DLPC350(t, sleep=no_sleep)
    c._sequence = 7
    t.queue_reply(h("C0 06 01 00 00"))  # stale: the reply to request 6 that had timed out
    t.queue_reply(h("C0 07 01 00 01"))
    assert c.hardware_status().initialized
    for _ in range(6):
        t.queue_reply(h("C0 01 01 00 00"))
    with pytest.raises(DLPC350ProtocolError, match="sequence byte 1, expected 8"):
        c.hardware_status()


def test_long_reply_is_reassembled():
    t = FakeHidTransport()
    t.open()
    c = DLPC350(t, sleep=no_sleep)
    data = bytes(range(100))
    t.queue_reply(bytes([0xC0, 0, 100, 0]) + data[:60])
    t.queue_reply(data[60:])
    assert c.read(Commands.MAILBOX_DATA, min_length=100) == data
    t.queue_reply(bytes([0xC0, 1, 100, 0]) + data[:60])
    with pytest.raises(DeviceTimeout, match="stopped after 60 of 100 bytes"):
        c.read(Commands.MAILBOX_DATA)


def test_short_reply_is_a_protocol_error():
    t = FakeHidTransport()
    t.open()
    c = DLPC350(t, sleep=no_sleep)
    t.queue_reply(h("C0 00 02 00 10 27"))
    with pytest.raises(DLPC350ProtocolError, match="2 data bytes, expected at least 8"):
        c.exposure_period()


def test_parameter_layouts():
    t = FakeHidTransport()
    t.open()
    c = DLPC350(t, sleep=no_sleep)
    for _ in range(6):
        t.queue_reply(bytes([0x40, len(t.written) % 256, 0, 0]))
    calls = [
        (lambda: c.set_exposure_period(4504, 4504), "00 40 00 0A 00 29 1A 98 11 00 00 98 11 00 00"),
        (lambda: c.set_pattern_source(PatternSource.flash), "00 40 01 03 00 22 1A 03"),
        (lambda: c.set_trigger_output(2, TriggerOutput(inverted=True)), "00 40 02 04 00 1E 1A 01 BB"),
        (lambda: c.set_standby(False), "00 40 03 03 00 00 02 00"),
        (lambda: c.start_validation(), "00 40 04 03 00 1A 1A 00"),
        (lambda: c.set_lut_control(LutControl(3, True, 3, 1)), "00 40 05 06 00 31 1A 02 01 02 00"),
    ]
    for i, (call, expected) in enumerate(calls):
        t._queued.clear()
        t.queue_reply(bytes([0x40, i, 0, 0]))
        call()
        assert t.written[-1] == report(expected), expected


def test_software_reset_asks_for_no_reply():
    t = FakeHidTransport()
    t.open()
    DLPC350(t, sleep=no_sleep).software_reset()
    assert t.written == [report("00 00 00 02 00 02 08")]


# ---------------------------------------------------------------- opening and reconnecting


def test_missing_device_says_so():
    with pytest.raises(DeviceNotFound, match=r"0451:6401.*not found.*powered.*rig devices"):
        FakeHidTransport(present=False).open()


def test_missing_permission_points_at_the_udev_rule():
    with pytest.raises(DevicePermissionError, match=r"permission denied.*deploy/udev/60-facetrack\.rules"):
        FakeHidTransport(permitted=False).open()


class FlakyTransport(FakeHidTransport):
    """The device drops off the bus once mid-write (a USB glitch) and comes straight back."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.glitches = 1

    def write(self, report):
        if self.glitches:
            self.glitches -= 1
            self.close()
            raise DeviceDisconnected("gone")
        super().write(report)
        self.queue_reply(bytes([0x40, report[2], 0, 0]))


def test_a_command_is_retried_after_a_reconnect():
    t = FlakyTransport()
    t.open()
    c = DLPC350(t, sleep=no_sleep)
    c.pattern_display(SequenceAction.stop)
    assert t.opens == 2 and t.written == [report("00 40 01 03 00 24 1A 00")]


def test_a_device_that_stays_away_fails_with_not_found():
    t = FakeHidTransport()
    t.open()
    t.unplug()
    with pytest.raises(DeviceNotFound, match="not found"):
        DLPC350(t, sleep=no_sleep).main_status()


# ---------------------------------------------------------------- the hidapi transport


class FakeHidDevice:
    def __init__(self, replies, fail_open=None):
        self.replies, self.fail_open = list(replies), fail_open
        self.written, self.read_args, self.path = [], [], None

    def open_path(self, path):
        if self.fail_open:
            raise self.fail_open
        self.path = path

    def write(self, data):
        self.written.append(bytes(data))
        return len(data)

    def read(self, size, timeout_ms):
        self.read_args.append((size, timeout_ms))
        return self.replies.pop(0) if self.replies else []

    def close(self):
        pass


class FakeHidModule:
    """cython-hidapi's module surface: enumerate() and device()."""

    def __init__(self, infos, device):
        self.infos, self._device = infos, device

    def enumerate(self, vid, pid):
        return [i for i in self.infos if (i["vendor_id"], i["product_id"]) == (vid, pid)]

    def device(self):
        return self._device


INFO = {"vendor_id": 0x0451, "product_id": 0x6401, "path": b"0001:000a:00", "serial_number": "A1",
        "interface_number": 0}


def test_hidapi_transport_sends_65_byte_reports_and_reads_64():
    dev = FakeHidDevice([list(h("C0 00 01 00 01").ljust(64, b"\0"))])
    t = HidapiTransport(module=FakeHidModule([INFO], dev))
    c = DLPC350(t, timeout_s=0.5, sleep=no_sleep)
    c.open()
    assert dev.path == b"0001:000a:00"
    assert c.hardware_status().initialized
    assert dev.written == [report("00 C0 00 02 00 0A 1A")]
    assert dev.read_args == [(64, 500)]


def test_hidapi_transport_picks_the_projector_by_serial():
    dev = FakeHidDevice([])
    other = dict(INFO, serial_number="B2", path=b"0001:000b:00")
    t = HidapiTransport(serial="B2", module=FakeHidModule([INFO, other], dev))
    t.open()
    assert dev.path == b"0001:000b:00"
    with pytest.raises(DeviceNotFound, match=r"serial C3\): not found; projectors found: serial A1, B2"):
        HidapiTransport(serial="C3", module=FakeHidModule([INFO, other], dev)).open()


def test_hidapi_transport_missing_device():
    with pytest.raises(DeviceNotFound, match="0451:6401.*not found"):
        HidapiTransport(module=FakeHidModule([], FakeHidDevice([]))).open()


def test_hidapi_transport_permission_denied_names_the_node(monkeypatch):
    import rig.hardware.usb as usb

    monkeypatch.setattr(usb, "node_access", lambda p, *a: NodeAccess(str(p), True, False, "crw-rw-r--", "root",
                                                                      "root"))
    dev = FakeHidDevice([], fail_open=OSError("open failed"))
    with pytest.raises(DevicePermissionError,
                       match=r"/dev/bus/usb/001/010.*deploy/udev/60-facetrack\.rules.*plugdev"):
        HidapiTransport(module=FakeHidModule([INFO], dev)).open()


def test_hidapi_transport_write_failure_is_a_disconnect():
    class Gone(FakeHidDevice):
        def write(self, data):
            return -1

    t = HidapiTransport(module=FakeHidModule([INFO], Gone([])))
    t.open()
    with pytest.raises(DeviceDisconnected, match="unplugged"):
        t.write(report("00"))
    assert not t.is_open
