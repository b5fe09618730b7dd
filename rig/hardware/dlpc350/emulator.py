"""A model of the DLPC350 controller at the USB HID level, and the in-process transport to it.

:class:`EmulatedHidTransport` hands the host's reports to an
:class:`EmulatedDLPC350` and returns its replies: the transport of the dry
runs (``projector.transport: emulated`` in a rig configuration) and of the
tests. The controller keeps the settings the host writes, and behaves as the
Programmer's Guide (DLPU010) describes:

- replies echo the flags (plus the error bit) and the sequence byte, and
  carry the data right after the 4-byte header; long replies continue in
  further reports;
- writes asking for a reply get an acknowledgement; an unknown command, an
  out-of-range parameter, a sequence setting changed while the sequence
  runs, LUT data with no mailbox open, or a start without a valid LUT get the
  error flag;
- the LUT validation is busy (bit 7) for a few polls, then reports the
  guide's five checks as the model below computes them;
- with TRIG_IN_1 pulses (:meth:`trigger_in`, software mode) or
  :meth:`advance` (internal and VSYNC modes) it shows the LUT's patterns in
  order and calls the ``on_trigger_out`` callbacks, one per pattern;
- faults: :meth:`stop_answering` (the known LightCrafter hang, cleared by a
  USB reset, :meth:`reset`): no replies, and the sequencer stands still (no
  patterns, no trigger-out pulses, TRIG_IN_1 ignored).

The validation checks are this model's reading of the guide's bits, not the
firmware's code: bit 0 exposure shorter than the bit depth's minimum or
longer than the period; bit 1 a pattern number beyond the frame's planes;
bit 2 a shared trigger out combined with a black fill; bit 3 an exposure
shorter than its period without a black fill; bit 4 exposure and period
closer than 230 µs but not equal.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from rig.hardware.dlpc350.commands import Commands
from rig.hardware.dlpc350.framing import (
    FLAG_ERROR,
    FLAG_READ,
    FLAG_REPLY,
    PRODUCT_ID,
    REPORT_SIZE,
    VENDOR_ID,
    DLPC350ProtocolError,
)
from rig.hardware.dlpc350.registers import (
    BLACK_FILL_US,
    DMD_SIZE,
    MIN_EXPOSURE_US,
    LutControl,
    LutTrigger,
    PatternLutEntry,
)
from rig.hardware.errors import DeviceDisconnected

__all__ = ["EmulatedDLPC350", "EmulatedHidTransport", "ShownPattern"]

_SETTINGS_LOCKED_WHILE_RUNNING = {Commands.PATTERN_SOURCE.code, Commands.PATTERN_TRIGGER_MODE.code,
                                  Commands.EXPOSURE_FRAME_PERIOD.code, Commands.LUT_CONTROL.code,
                                  Commands.TRIGGER_OUT1.code, Commands.TRIGGER_OUT2.code,
                                  Commands.MAILBOX_CONTROL.code, Commands.DISPLAY_MODE.code}

# pattern number -> RGB channel of the 24-bit frame (G, R, B planes for 7- and 8-bit patterns)
_CHANNEL = (1, 0, 2)


@dataclass(frozen=True)
class ShownPattern:
    """One pattern the emulated projector showed."""

    index: int  #: position in the sequence since the start (0-based)
    lut_index: int  #: LUT entry
    image_index: int  #: flash image index (-1 for the video port)
    entry: PatternLutEntry


class EmulatedDLPC350:
    """The controller's state machine behind an :class:`EmulatedHidTransport`.

    Parameters
    ----------
    flash : dict image index -> (1140, 912, 3) uint8 RGB frame stored in flash.
    validation_polls : reads of the validation result that still report busy.
    validation_override : report this validation byte instead of the model's (fault injection).
    firmware_tag : str returned by the firmware tag command.
    """

    def __init__(self, flash: dict[int, np.ndarray] | None = None, validation_polls: int = 2,
                 validation_override: int | None = None, firmware_tag: str = "LCR4500 emulated"):
        self.flash = dict(flash or {})
        self.validation_polls = int(validation_polls)
        self.validation_override = validation_override
        self.firmware_tag = firmware_tag
        self.on_trigger_out: list[Callable[[ShownPattern], None]] = []
        self.video_frame: np.ndarray | None = None
        self.log: list[tuple[str, int, bytes]] = []  #: (read|write, command code, data) of every request
        self.power_on()

    # -- state

    def power_on(self) -> None:
        """The state after power-up or reset."""
        self.answering = True
        self.standby = False
        self.display_mode = 0  # video mode after reset
        self.input_source = 0x08
        self.pattern_source = 3
        self.trigger_mode = 1
        self.exposure_us, self.period_us = 8333, 8333
        self.trigger_out1 = bytes([0, 0xBB, 0xBB])
        self.trigger_out2 = bytes([0, 0xBB])
        self.lut_control = LutControl(1, True, 1, 1)
        self.mailbox = 0
        self.mailbox_address = 0
        self.pattern_lut = [b"\x00\x00\x00"] * 128
        self.image_lut = [0] * 64
        self.sequence_state = 0  # 0 stop, 1 pause, 2 start
        self.hardware_status = 0x01
        self.system_status = 0x01
        self.gamma = False
        self.validated = False
        self._validation_busy = 0
        self._validation_result = 0
        self._pending: tuple[int, int, int, bytearray] | None = None
        self.shown: list[ShownPattern] = []
        self._position = 0

    def reset(self) -> None:
        """A USB port reset: the controller reboots to its power-on state."""
        self.power_on()

    def stop_answering(self) -> None:
        """Model the LightCrafter 4500 hang: no replies, no effect, no patterns until :meth:`reset`."""
        self.answering = False

    @property
    def main_status(self) -> int:
        running = self.sequence_state == 2 and self.display_mode == 1
        return (0x02 if running else 0) | (0x08 if self.gamma else 0)

    @property
    def entries(self) -> list[PatternLutEntry]:
        return [PatternLutEntry.from_bytes(self.pattern_lut[i]) for i in range(self.lut_control.n_entries)]

    # -- the HID side

    def handle(self, report: bytes) -> list[bytes]:
        """One output report (64 bytes, no report ID) in; the reply reports out."""
        if not self.answering:
            return []
        report = bytes(report)
        if self._pending is not None:
            flags, seq, length, payload = self._pending
            payload += report[:length - len(payload)]
            if len(payload) < length:
                return []
            self._pending = None
            return self._dispatch(flags, seq, bytes(payload))
        flags, seq, length = report[0], report[1], report[2] | (report[3] << 8)
        payload = bytearray(report[4:4 + length])
        if len(payload) < length:
            self._pending = (flags, seq, length, payload)
            return []
        return self._dispatch(flags, seq, bytes(payload))

    def _dispatch(self, flags: int, seq: int, payload: bytes) -> list[bytes]:
        if len(payload) < 2:
            return [self._reply(flags | FLAG_ERROR, seq, b"")] if flags & FLAG_REPLY else []
        code = payload[0] | (payload[1] << 8)
        data = payload[2:]
        read = bool(flags & FLAG_READ)
        self.log.append(("read" if read else "write", code, data))
        try:
            answer = self._read(code, data) if read else self._write(code, data)
            ok = True
        except (KeyError, ValueError, IndexError):
            answer, ok = b"", False
        if not (flags & FLAG_REPLY or read):
            return []
        return self._split(self._reply(flags | (0 if ok else FLAG_ERROR), seq, answer or b""))

    @staticmethod
    def _reply(flags: int, seq: int, data: bytes) -> bytes:
        return bytes([flags & 0xFF, seq, len(data) & 0xFF, len(data) >> 8]) + data

    @staticmethod
    def _split(message: bytes) -> list[bytes]:
        return [message[i:i + REPORT_SIZE].ljust(REPORT_SIZE, b"\x00") for i in range(0, max(len(message), 1),
                                                                                      REPORT_SIZE)]

    # -- commands

    def _read(self, code: int, data: bytes) -> bytes:
        C = Commands
        if code == C.POWER_CONTROL.code:
            return bytes([int(self.standby)])
        if code == C.DISPLAY_MODE.code:
            return bytes([self.display_mode])
        if code == C.INPUT_SOURCE.code:
            return bytes([self.input_source])
        if code == C.PATTERN_SOURCE.code:
            return bytes([self.pattern_source])
        if code == C.PATTERN_TRIGGER_MODE.code:
            return bytes([self.trigger_mode])
        if code == C.PATTERN_START_STOP.code:
            return bytes([self.sequence_state])
        if code == C.EXPOSURE_FRAME_PERIOD.code:
            return self.exposure_us.to_bytes(4, "little") + self.period_us.to_bytes(4, "little")
        if code == C.TRIGGER_OUT1.code:
            return self.trigger_out1
        if code == C.TRIGGER_OUT2.code:
            return self.trigger_out2
        if code == C.LUT_CONTROL.code:
            return self.lut_control.to_bytes()
        if code == C.HARDWARE_STATUS.code:
            return bytes([self.hardware_status])
        if code == C.SYSTEM_STATUS.code:
            return bytes([self.system_status])
        if code == C.MAIN_STATUS.code:
            return bytes([self.main_status])
        if code == C.LUT_VALIDATE.code:
            if self._validation_busy > 0:
                self._validation_busy -= 1
                return b"\x80"
            return bytes([self._validation_result])
        if code == C.MAILBOX_DATA.code:
            if self.mailbox == 2:
                n = self.lut_control.n_entries
                return b"".join(self.pattern_lut[self.mailbox_address + i] for i in range(n))
            if self.mailbox == 1:
                return bytes(self.image_lut[:self.lut_control.n_images])
            raise ValueError("no mailbox open")
        if code == C.FIRMWARE_TAG.code:
            return self.firmware_tag.encode("ascii")[:31].ljust(32, b"\x00")
        if code == C.IMAGES_IN_FLASH.code:
            return bytes([len(self.flash)])
        if code == C.VERSION.code:
            return bytes(16)
        raise KeyError(code)

    def _write(self, code: int, data: bytes) -> bytes:
        C = Commands
        if self.sequence_state == 2 and code in _SETTINGS_LOCKED_WHILE_RUNNING:
            raise ValueError("stop the sequence first")
        one = data[0] if data else None
        if code == C.POWER_CONTROL.code:
            self.standby = _check(one, (0, 1)) == 1
        elif code == C.DISPLAY_MODE.code:
            self.display_mode = _check(one, (0, 1))
            self.sequence_state = 0
        elif code == C.INPUT_SOURCE.code:
            if one is None or (one & 7) > 3 or (one >> 3) > 5:
                raise ValueError("input source")
            self.input_source = one
        elif code == C.PATTERN_SOURCE.code:
            self.pattern_source = _check(one, (0, 3))
            self.validated = False
        elif code == C.PATTERN_TRIGGER_MODE.code:
            self.trigger_mode = _check(one, range(5))
            self.validated = False
        elif code == C.PATTERN_START_STOP.code:
            action = _check(one, (0, 1, 2))
            if action == 2:
                if self.display_mode != 1 or not self.validated:
                    raise ValueError("start without a validated LUT in pattern mode")
                if self.sequence_state == 0:
                    self._position = 0
            self.sequence_state = action
        elif code == C.EXPOSURE_FRAME_PERIOD.code:
            if len(data) != 8:
                raise ValueError("exposure and period")
            self.exposure_us = int.from_bytes(data[0:4], "little")
            self.period_us = int.from_bytes(data[4:8], "little")
            self.validated = False
        elif code == C.TRIGGER_OUT1.code:
            self.trigger_out1 = _delays(data, 3)
            self.validated = False
        elif code == C.TRIGGER_OUT2.code:
            self.trigger_out2 = _delays(data, 2)
            self.validated = False
        elif code == C.LUT_CONTROL.code:
            if len(data) != 4 or data[1] > 1 or data[0] > 127 or data[3] > 63:
                raise ValueError("LUT control")
            self.lut_control = LutControl.from_bytes(data)
            self.validated = False
        elif code == C.MAILBOX_CONTROL.code:
            self.mailbox = _check(one, (0, 1, 2, 3))
            self.mailbox_address = 0
        elif code == C.MAILBOX_ADDRESS.code:
            self.mailbox_address = _check(one, range(128))
        elif code == C.MAILBOX_DATA.code:
            self._mailbox_data(data)
        elif code == C.LUT_VALIDATE.code:
            self._validation_busy = self.validation_polls
            self._validation_result = (self._validate() if self.validation_override is None
                                       else self.validation_override)
            self.validated = (self._validation_result & 0x1F) == 0
        elif code == C.LED_ENABLE.code or code == C.LED_CURRENT.code:
            pass
        elif code == C.SOFTWARE_RESET.code:
            self.power_on()
        else:
            raise KeyError(code)
        return b""

    def _mailbox_data(self, data: bytes) -> None:
        if self.mailbox == 2:
            if len(data) % 3 or self.mailbox_address + len(data) // 3 > 128:
                raise ValueError("pattern LUT data")
            for i in range(len(data) // 3):
                self.pattern_lut[self.mailbox_address + i] = bytes(data[3 * i:3 * i + 3])
            self.mailbox_address += len(data) // 3
        elif self.mailbox == 1:
            # TI's SendImageLut sends a 2-entry image LUT in reverse order
            indices = list(data[::-1]) if len(data) == 2 else list(data)
            for i, v in enumerate(indices):
                self.image_lut[self.mailbox_address + i] = v
            self.mailbox_address += len(indices)
        else:
            raise ValueError("no mailbox open")
        self.validated = False

    def _validate(self) -> int:
        result = 0
        entries = self.entries
        e, p = self.exposure_us, self.period_us
        depth = max(x.bit_depth for x in entries)
        if e > p or e < MIN_EXPOSURE_US[depth]:
            result |= 0x01
        for x in entries:
            planes = 24 // x.bit_depth if x.bit_depth in (1, 2, 3, 4, 6, 8) else 3
            if x.pattern_number >= planes:
                result |= 0x02
            if x.trigger_out_previous and x.insert_black:
                result |= 0x04
            if e < p and not x.insert_black:
                result |= 0x08
        if e != p and p - e < BLACK_FILL_US:
            result |= 0x10
        return result

    # -- showing patterns

    def _show_next(self) -> ShownPattern:
        entries = self.entries
        n = len(entries)
        k = self._position
        lut_index = k % n
        if not self.lut_control.repeat and k >= n:
            raise RuntimeError("the sequence was shown once (repeat off) and has ended")
        frame_number = sum(1 for x in entries[:lut_index + 1] if x.buffer_swap) - 1
        image = self.image_lut[max(frame_number, 0)] if self.pattern_source == 3 else -1
        shown = ShownPattern(index=k, lut_index=lut_index, image_index=image, entry=entries[lut_index])
        self.shown.append(shown)
        self._position += 1
        for callback in self.on_trigger_out:
            callback(shown)
        return shown

    def trigger_in(self) -> ShownPattern | None:
        """A rising edge on TRIG_IN_1: the next pattern (software-triggered sequence); None when hung."""
        if not self.answering:
            return None  # the hung controller shows nothing and pulses no trigger out
        if self.sequence_state != 2 or self.display_mode != 1:
            raise RuntimeError("TRIG_IN_1 pulse while the sequence isn't running")
        if self.trigger_mode != 1 or self.entries[self._position % len(self.entries)].trigger not in (
                LutTrigger.external_positive, LutTrigger.none):
            raise RuntimeError("TRIG_IN_1 pulse, but the LUT doesn't wait for it")
        return self._show_next()

    def advance(self, n: int = 1) -> list[ShownPattern]:
        """The internal timer (or VSYNC) moves on by ``n`` patterns (none while hung)."""
        if not self.answering:
            return []
        if self.sequence_state != 2 or self.display_mode != 1:
            raise RuntimeError("the sequence isn't running")
        return [self._show_next() for _ in range(n)]

    def displayed_image(self, shown: ShownPattern) -> np.ndarray:
        """(1140, 912) float64 in [0, 1]: the relative intensity the DMD shows for ``shown``."""
        frame = self.video_frame if shown.image_index < 0 else self.flash.get(shown.image_index)
        w, h = DMD_SIZE
        if frame is None or frame.shape != (h, w, 3):
            raise KeyError(f"no 24-bit frame for image {shown.image_index}")
        x = shown.entry
        plane = frame[..., _CHANNEL[x.pattern_number]].astype(np.int64)
        levels = plane >> (8 - x.bit_depth)
        image = levels / (2**x.bit_depth - 1)
        return 1.0 - image if x.invert else image


def _check(value, allowed) -> int:
    if value is None or value not in allowed:
        raise ValueError(f"parameter {value}")
    return int(value)


def _delays(data: bytes, n: int) -> bytes:
    if len(data) != n or data[0] > 1 or any(b > 0xD5 for b in data[1:]):
        raise ValueError("trigger output")
    return bytes(data)


class EmulatedHidTransport:
    """A :class:`~rig.hardware.dlpc350.transport.HidTransport` to an :class:`EmulatedDLPC350` in this process.

    Each output report goes to ``device.handle``; the reports it answers are
    read back in order. :meth:`reset` is the USB port reset that clears the
    controller's hang (:meth:`EmulatedDLPC350.stop_answering`).

    Parameters
    ----------
    device : EmulatedDLPC350, or any object with ``handle(report) -> list of reports`` and ``reset()``;
        None: nothing answers.
    serial : str or None, the USB serial number it reports in :attr:`description`.
    """

    _kind = "emulated"

    def __init__(self, device, *, serial: str | None = None):
        self.device = device
        self.serial = serial
        self._queued: deque[bytes] = deque()
        self._open = False

    @property
    def description(self) -> str:
        s = f" serial {self.serial}" if self.serial else ""
        return f"DLPC350 (USB {VENDOR_ID:04x}:{PRODUCT_ID:04x}{s}, {self._kind})"

    @property
    def is_open(self) -> bool:
        return self._open

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def _require_open(self) -> None:
        if not self._open:
            raise DeviceDisconnected(f"{self.description}: not open (unplugged?)")

    def _queue(self, report: bytes) -> None:
        self._queued.append(bytes(report).ljust(REPORT_SIZE, b"\x00"))

    def write(self, report: bytes) -> None:
        """Hand one output report (65 bytes: report ID 0 + 64) to the controller and queue its replies."""
        self._require_open()
        report = bytes(report)
        if len(report) != REPORT_SIZE + 1 or report[0] != 0:
            raise DLPC350ProtocolError(f"report: expected {REPORT_SIZE + 1} bytes starting with report ID 0, "
                                       f"got {len(report)} bytes starting with {report[:1].hex()}")
        if self.device is not None:
            for r in self.device.handle(report[1:]):
                self._queue(r)

    def read(self, timeout_s: float) -> bytes | None:
        """The next reply report (64 bytes), or None when the controller has nothing to say (no waiting)."""
        self._require_open()
        return self._queued.popleft() if self._queued else None

    def reset(self) -> None:
        """The USB port reset: the controller reboots, unread replies are lost, the transport is closed."""
        self._open = False
        self._queued.clear()
        if self.device is not None:
            self.device.reset()
