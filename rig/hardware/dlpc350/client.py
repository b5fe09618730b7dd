"""The DLPC350's USB commands over a :class:`~rig.hardware.dlpc350.transport.HidTransport`."""

from __future__ import annotations

import math
import time
from typing import Callable, Sequence

from rig.devices import DeviceTimeout
from rig.hardware.dlpc350.commands import Command, Commands, DLPC350CommandError
from rig.hardware.dlpc350.framing import DLPC350ProtocolError, Reply, decode_reply_header, encode_request
from rig.hardware.dlpc350.registers import (
    DisplayMode,
    InputSource,
    LutControl,
    PatternLutEntry,
    PatternSource,
    PatternTriggerMode,
    PortWidth,
    SequenceAction,
    TriggerOutput,
)
from rig.hardware.dlpc350.status import HardwareStatus, MainStatus, Status, SystemStatus, ValidationResult
from rig.hardware.dlpc350.transport import HidTransport
from rig.hardware.errors import DeviceDisconnected

__all__ = ["DLPC350"]


class DLPC350:
    """The DLPC350's USB commands over a :class:`HidTransport`.

    Parameters
    ----------
    transport : HidTransport
    timeout_s : float, how long to wait for each reply.
    reconnects : int, how often a command is retried after the device went
        away mid-command (unplugged and replugged, or reset) before the error
        passes on.
    sleep : callable(seconds), used while polling (tests inject a fake).
    """

    def __init__(self, transport: HidTransport, timeout_s: float = 2.0, reconnects: int = 1,
                 sleep: Callable[[float], None] = time.sleep):
        if not isinstance(transport, HidTransport):
            raise TypeError(f"transport: expected a HidTransport, got {type(transport).__name__}")
        timeout_s = float(timeout_s)
        if not (timeout_s > 0 and math.isfinite(timeout_s)):
            raise ValueError(f"timeout_s: expected a finite timeout > 0, got {timeout_s}")
        self.transport = transport
        self.timeout_s = timeout_s
        self.reconnects = int(reconnects)
        self._sleep = sleep
        self._sequence = 0

    # -- plumbing

    @property
    def is_open(self) -> bool:
        return self.transport.is_open

    def open(self) -> None:
        self.transport.open()

    def close(self) -> None:
        self.transport.close()

    def _next_sequence(self) -> int:
        seq = self._sequence
        self._sequence = (self._sequence + 1) & 0xFF
        return seq

    def _transact(self, command: Command, data: bytes, read: bool, reply: bool) -> Reply | None:
        attempts = self.reconnects + 1
        for attempt in range(attempts):
            try:
                if not self.transport.is_open:
                    self.transport.open()
                return self._transact_once(command, data, read, reply)
            except DeviceDisconnected:
                if attempt + 1 >= attempts:
                    raise
                self.transport.close()
                self._sleep(0.5)
        raise AssertionError("unreachable")  # pragma: no cover

    def _transact_once(self, command: Command, data: bytes, read: bool, reply: bool) -> Reply | None:
        seq = self._next_sequence()
        for report in encode_request(command, data, read=read, reply=reply, sequence=seq):
            self.transport.write(report)
        if not (read or reply):
            return None
        stale = 0
        while True:
            first = self.transport.read(self.timeout_s)
            if first is None:
                raise DeviceTimeout(
                    f"{self.transport.description}: no reply to {command} within {self.timeout_s:g} s. If it keeps "
                    "happening the projector has stopped answering (a known LightCrafter 4500 fault): "
                    "`rig devices --reset-projector` resets its USB port")
            flags, rseq, length = decode_reply_header(first)
            if rseq == seq:
                break
            stale += 1  # a late reply to an earlier request that timed out
            if stale > 4:
                raise DLPC350ProtocolError(f"{self.transport.description}: reply to {command} has sequence byte "
                                           f"{rseq}, expected {seq}")
        body = bytes(first[4:4 + length])
        while len(body) < length:
            more = self.transport.read(self.timeout_s)
            if more is None:
                raise DeviceTimeout(f"{self.transport.description}: reply to {command} stopped after {len(body)} "
                                    f"of {length} bytes")
            body += bytes(more[:length - len(body)])
        result = Reply(flags, rseq, body)
        if result.error:
            what = "read" if read else "write"
            raise DLPC350CommandError(
                command, f"{self.transport.description}: the controller refused the {what} of {command} "
                         f"(error flag in its reply: unknown command, or invalid parameters"
                         f"{' ' + data.hex(' ') if data else ''})")
        return result

    def read(self, command: Command, params: bytes = b"", min_length: int = 1) -> bytes:
        """Read ``command``'s data (with its read parameters, if it takes any)."""
        reply = self._transact(command, bytes(params), read=True, reply=True)
        if len(reply.data) < min_length:
            raise DLPC350ProtocolError(f"{self.transport.description}: reply to {command} has {len(reply.data)} "
                                       f"data bytes, expected at least {min_length}")
        return reply.data

    def write(self, command: Command, data: bytes = b"", reply: bool = True) -> None:
        """Write ``command`` with ``data``; with ``reply`` the controller's acknowledgement is checked."""
        self._transact(command, bytes(data), read=False, reply=reply)

    # -- power, mode, sources

    def set_standby(self, standby: bool) -> None:
        self.write(Commands.POWER_CONTROL, bytes([int(bool(standby))]))

    def standby(self) -> bool:
        return bool(self.read(Commands.POWER_CONTROL)[0] & 0x03)

    def set_display_mode(self, mode: DisplayMode) -> None:
        self.write(Commands.DISPLAY_MODE, bytes([DisplayMode(mode)]))

    def display_mode(self) -> DisplayMode:
        return DisplayMode.pattern if self.read(Commands.DISPLAY_MODE)[0] else DisplayMode.video

    def set_input_source(self, source: InputSource, port_width: PortWidth = PortWidth.bits_24) -> None:
        self.write(Commands.INPUT_SOURCE, bytes([InputSource(source) | (PortWidth(port_width) << 3)]))

    def input_source(self) -> tuple[InputSource, PortWidth]:
        b = self.read(Commands.INPUT_SOURCE)[0]
        return InputSource(b & 0x07), PortWidth(b >> 3)

    def set_pattern_source(self, source: PatternSource) -> None:
        self.write(Commands.PATTERN_SOURCE, bytes([PatternSource(source).code]))

    def pattern_source(self) -> PatternSource:
        return PatternSource.video if self.read(Commands.PATTERN_SOURCE)[0] == 0 else PatternSource.flash

    # -- pattern sequence

    def set_trigger_mode(self, mode: PatternTriggerMode) -> None:
        self.write(Commands.PATTERN_TRIGGER_MODE, bytes([PatternTriggerMode(mode)]))

    def trigger_mode(self) -> PatternTriggerMode:
        return PatternTriggerMode(self.read(Commands.PATTERN_TRIGGER_MODE)[0])

    def set_exposure_period(self, exposure_us: int, period_us: int) -> None:
        """Pattern exposure and frame period, µs (exposure == period, or exposure <= period - 230)."""
        exposure_us, period_us = int(exposure_us), int(period_us)
        for name, v in (("exposure_us", exposure_us), ("period_us", period_us)):
            if not 0 < v < 2**32:
                raise ValueError(f"{name}: expected 1..{2**32 - 1} µs, got {v}")
        self.write(Commands.EXPOSURE_FRAME_PERIOD, exposure_us.to_bytes(4, "little") + period_us.to_bytes(4, "little"))

    def exposure_period(self) -> tuple[int, int]:
        d = self.read(Commands.EXPOSURE_FRAME_PERIOD, min_length=8)
        return int.from_bytes(d[0:4], "little"), int.from_bytes(d[4:8], "little")

    def set_trigger_output(self, output: int, config: TriggerOutput) -> None:
        command = Commands.TRIGGER_OUT1 if output == 1 else Commands.TRIGGER_OUT2
        self.write(command, config.to_bytes(output))

    def trigger_output(self, output: int) -> TriggerOutput:
        if output not in (1, 2):
            raise ValueError(f"output: expected 1 or 2, got {output}")
        command = Commands.TRIGGER_OUT1 if output == 1 else Commands.TRIGGER_OUT2
        return TriggerOutput.from_bytes(self.read(command, min_length=3 if output == 1 else 2))

    def set_lut_control(self, control: LutControl) -> None:
        self.write(Commands.LUT_CONTROL, control.to_bytes())

    def lut_control(self) -> LutControl:
        return LutControl.from_bytes(self.read(Commands.LUT_CONTROL, min_length=4))

    def write_pattern_lut(self, entries: Sequence[PatternLutEntry]) -> None:
        """Open the pattern mailbox, write every entry from offset 0, close it (as TI's SendPatLut)."""
        entries = list(entries)
        if not 1 <= len(entries) <= 128:
            raise ValueError(f"entries: expected 1..128 LUT entries, got {len(entries)}")
        self.write(Commands.MAILBOX_CONTROL, b"\x02")
        try:
            self.write(Commands.MAILBOX_ADDRESS, b"\x00")
            self.write(Commands.MAILBOX_DATA, b"".join(e.to_bytes() for e in entries))
        finally:
            self.write(Commands.MAILBOX_CONTROL, b"\x00")

    def read_pattern_lut(self, n_entries: int) -> list[PatternLutEntry]:
        if not 1 <= n_entries <= 128:
            raise ValueError(f"n_entries: expected 1..128, got {n_entries}")
        self.write(Commands.MAILBOX_CONTROL, b"\x02")
        try:
            self.write(Commands.MAILBOX_ADDRESS, b"\x00")
            raw = self.read(Commands.MAILBOX_DATA, min_length=3 * n_entries)
        finally:
            self.write(Commands.MAILBOX_CONTROL, b"\x00")
        return [PatternLutEntry.from_bytes(raw[3 * i:3 * i + 3]) for i in range(n_entries)]

    def write_image_lut(self, image_indices: Sequence[int]) -> None:
        """The flash images of the sequence, in order (image index LUT, mailbox 1).

        A 2-entry LUT is sent in reverse order, as TI's ``DLPC350_SendImageLut`` does.
        """
        idx = [int(i) for i in image_indices]
        if not 1 <= len(idx) <= 64 or any(not 0 <= i <= 255 for i in idx):
            raise ValueError(f"image_indices: expected 1..64 flash image indices 0..255, got {idx}")
        data = bytes(idx[::-1] if len(idx) == 2 else idx)
        self.write(Commands.MAILBOX_CONTROL, b"\x01")
        try:
            self.write(Commands.MAILBOX_ADDRESS, b"\x00")
            self.write(Commands.MAILBOX_DATA, data)
        finally:
            self.write(Commands.MAILBOX_CONTROL, b"\x00")

    def pattern_display(self, action: SequenceAction) -> None:
        self.write(Commands.PATTERN_START_STOP, bytes([SequenceAction(action)]))

    def pattern_display_state(self) -> SequenceAction:
        return SequenceAction(self.read(Commands.PATTERN_START_STOP)[0] & 0x03)

    def start_validation(self) -> None:
        self.write(Commands.LUT_VALIDATE, b"\x00")

    def validation_result(self) -> ValidationResult | None:
        """The validation result, or None while the controller is still validating (bit 7 set)."""
        b = self.read(Commands.LUT_VALIDATE)[0]
        return None if b & 0x80 else ValidationResult(b)

    def validate(self, timeout_s: float = 5.0, poll_s: float = 0.01) -> ValidationResult:
        """Start the LUT validation and poll until it ends (raises :class:`DeviceTimeout`)."""
        self.start_validation()
        n_polls = max(1, int(math.ceil(timeout_s / poll_s)))
        for _ in range(n_polls):
            result = self.validation_result()
            if result is not None:
                return result
            self._sleep(poll_s)
        raise DeviceTimeout(f"{self.transport.description}: pattern LUT validation still busy after {timeout_s:g} s")

    # -- status and housekeeping

    def hardware_status(self) -> HardwareStatus:
        return HardwareStatus(self.read(Commands.HARDWARE_STATUS)[0])

    def system_status(self) -> SystemStatus:
        return SystemStatus(self.read(Commands.SYSTEM_STATUS)[0])

    def main_status(self) -> MainStatus:
        return MainStatus(self.read(Commands.MAIN_STATUS)[0])

    def status(self) -> Status:
        return Status(self.hardware_status(), self.system_status(), self.main_status())

    def firmware_tag(self) -> str:
        raw = self.read(Commands.FIRMWARE_TAG)
        return raw.split(b"\x00", 1)[0][:32].decode("ascii", errors="replace")

    def images_in_flash(self) -> int:
        return self.read(Commands.IMAGES_IN_FLASH)[0]

    def software_reset(self) -> None:
        """Reset the controller (it reboots and drops off the bus for a few seconds; no reply)."""
        self.write(Commands.SOFTWARE_RESET, b"", reply=False)
