"""The TI DLP LightCrafter 4500 (DLPC350 controller) over USB HID.

Protocol
--------
After TI's *DLPC350 Programmer's Guide* (DLPU010), section 1.2 "USB
interface", cross-checked with TI's LightCrafter 4500 control software
(``dlpc350_api.cpp``, ``dlpc350_usb.cpp``). Every transfer is one 64-byte HID
report; hidapi's ``write`` takes the report ID (always 0) in front, so an
output report is 65 bytes. A request is::

    byte 0      flags     bit 7: 1 = read, 0 = write
                          bit 6: 1 = the host wants a reply
                          bit 5: error (set by the controller in a reply)
                          bits 4..3 reserved, bits 2..0 destination (0 = projector control)
    byte 1      sequence  echoed in the reply
    bytes 2..3  length    of the payload, little-endian
    bytes 4..   payload   the 16-bit command CMD2 << 8 | CMD3, least significant byte first
                          (so CMD3, then CMD2), then the command's data

A payload longer than 60 bytes continues in further 64-byte reports of raw
payload bytes (no header). A reply has the same header (flags as sent, plus
the error bit; the sequence as sent; the length of its data) followed by the
data; writes sent with the reply bit get an acknowledgement whose error bit
says whether the command failed. Multi-byte parameters are little-endian.

Patterns
--------
The DLPC350 shows one 24-bit frame (912 x 1140, from its flash or from the
video port) as a sequence of bit planes. Three 8-bit patterns take the green,
red and blue planes in that order (pattern numbers 0, 1, 2 of the pattern
LUT; :func:`rig.patterns.pack_dlpc350` packs them). Each pattern has its own
LUT entry, so TRIG_OUT_1 pulses at the start of every pattern; TRIG_OUT_2
pulses once per sequence.

Examples
--------
With the emulated controller of :mod:`rig.hardware.dlpc350_emulator`:

>>> from rig.hardware.dlpc350_emulator import EmulatedDLPC350
>>> from rig.patterns import PatternSpec, fringe_patterns
>>> from rig.devices import PatternSequence
>>> device = EmulatedDLPC350()
>>> with DLPC350Projector(FakeHidTransport(device), flash_images=(0,)) as projector:
...     projector.configure(fringe_patterns(PatternSpec()), PatternSequence())
...     projector.start()
...     device.main_status & 0x02  # sequencer running
2
"""

from __future__ import annotations

import enum
import math
import re
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, NamedTuple, Protocol, Sequence, runtime_checkable

import numpy as np

from rig.devices import ContextDevice, DeviceError, DeviceTimeout, PatternSequence, TriggerMode
from rig.hardware.errors import (
    UDEV_HINT,
    DeviceDisconnected,
    DeviceNotFound,
    DevicePermissionError,
    MissingBackend,
)
from rig.patterns import pack_dlpc350

__all__ = [
    "VENDOR_ID",
    "PRODUCT_ID",
    "REPORT_SIZE",
    "DMD_SIZE",
    "MIN_EXPOSURE_US",
    "BLACK_FILL_US",
    "Command",
    "Commands",
    "DLPC350CommandError",
    "DLPC350ProtocolError",
    "Reply",
    "encode_request",
    "decode_reply_header",
    "DisplayMode",
    "InputSource",
    "PortWidth",
    "PatternSource",
    "PatternTriggerMode",
    "LutTrigger",
    "Leds",
    "SequenceAction",
    "PatternLutEntry",
    "TriggerOutput",
    "LutControl",
    "HardwareStatus",
    "SystemStatus",
    "MainStatus",
    "Status",
    "ValidationResult",
    "HidTransport",
    "HidapiTransport",
    "FakeHidTransport",
    "DLPC350",
    "DLPC350Projector",
    "pattern_lut",
]

VENDOR_ID = 0x0451  #: Texas Instruments
PRODUCT_ID = 0x6401  #: DLPC350 (LightCrafter 4500)
REPORT_SIZE = 64  #: bytes of one HID report, without the report ID
DMD_SIZE = (912, 1140)  #: (width, height) of the DLP4500 DMD in pattern mode, pixels

#: Shortest exposure of a pattern of each bit depth, µs (DLPU010, pattern display exposure).
MIN_EXPOSURE_US = {1: 235, 2: 700, 3: 1570, 4: 1700, 5: 2000, 6: 2500, 7: 4500, 8: 8333}
#: A pattern shorter than its period needs a black fill of at least this long, µs.
BLACK_FILL_US = 230

FLAG_READ = 0x80
FLAG_REPLY = 0x40
FLAG_ERROR = 0x20
_FIRST_PAYLOAD = REPORT_SIZE - 4  # payload bytes in the first report, after the 4-byte header

#: TRIG_OUT delay codes: 0x00 = -20.05 µs, 0xBB = 0, 107.2 ns per step, up to 0xD5 = +2.787 µs.
_DELAY_STEP_US = 0.1072
_DELAY_ZERO = 0xBB
_DELAY_MAX = 0xD5


class Command(NamedTuple):
    """One DLPC350 USB command: the guide's CMD2 and CMD3 bytes."""

    name: str
    cmd2: int
    cmd3: int

    @property
    def code(self) -> int:
        """The 16-bit command, CMD2 << 8 | CMD3."""
        return (self.cmd2 << 8) | self.cmd3

    def __str__(self) -> str:
        return f"{self.name} (0x{self.cmd2:02X} 0x{self.cmd3:02X})"


class Commands:
    """The commands this driver uses (DLPU010 command table, USB CMD2 CMD3)."""

    POWER_CONTROL = Command("power control", 0x02, 0x00)
    VERSION = Command("version", 0x02, 0x05)
    SOFTWARE_RESET = Command("software reset", 0x08, 0x02)
    LED_CURRENT = Command("LED current", 0x0B, 0x01)
    INPUT_SOURCE = Command("input source selection", 0x1A, 0x00)
    LED_ENABLE = Command("LED enable", 0x1A, 0x07)
    HARDWARE_STATUS = Command("hardware status", 0x1A, 0x0A)
    SYSTEM_STATUS = Command("system status", 0x1A, 0x0B)
    MAIN_STATUS = Command("main status", 0x1A, 0x0C)
    LUT_VALIDATE = Command("pattern LUT validation", 0x1A, 0x1A)
    DISPLAY_MODE = Command("display mode selection", 0x1A, 0x1B)
    TRIGGER_OUT1 = Command("trigger out 1 control", 0x1A, 0x1D)
    TRIGGER_OUT2 = Command("trigger out 2 control", 0x1A, 0x1E)
    PATTERN_SOURCE = Command("pattern display data input source", 0x1A, 0x22)
    PATTERN_TRIGGER_MODE = Command("pattern trigger mode", 0x1A, 0x23)
    PATTERN_START_STOP = Command("pattern display start/stop", 0x1A, 0x24)
    EXPOSURE_FRAME_PERIOD = Command("pattern exposure and frame period", 0x1A, 0x29)
    LUT_CONTROL = Command("pattern display LUT control", 0x1A, 0x31)
    MAILBOX_ADDRESS = Command("pattern display LUT offset pointer", 0x1A, 0x32)
    MAILBOX_CONTROL = Command("pattern display LUT access control", 0x1A, 0x33)
    MAILBOX_DATA = Command("pattern display LUT data", 0x1A, 0x34)
    IMAGES_IN_FLASH = Command("number of images in flash", 0x1A, 0x42)
    FIRMWARE_TAG = Command("firmware tag", 0x1A, 0xFF)

    @classmethod
    def by_code(cls) -> dict[int, Command]:
        return {c.code: c for c in vars(cls).values() if isinstance(c, Command)}


class DLPC350CommandError(DeviceError):
    """The controller answered with the error flag: unknown command, or one that failed."""

    def __init__(self, command: Command, message: str):
        super().__init__(message)
        self.command = command


class DLPC350ProtocolError(DeviceError):
    """A reply that doesn't fit the protocol (wrong sequence byte, short packet, bad length)."""


# ---------------------------------------------------------------- packets


def encode_request(command: Command, data: bytes = b"", *, read: bool, reply: bool = True,
                   sequence: int = 0) -> list[bytes]:
    """The HID output reports of one request.

    Parameters
    ----------
    command : Command
    data : bytes, the command's parameters (for a read, any it takes).
    read : True for a read, False for a write.
    reply : ask the controller to answer (reads always do).
    sequence : 0..255, echoed in the reply.

    Returns
    -------
    list of bytes, each 65 long: report ID 0, then the 64-byte report.
    """
    data = bytes(data)
    if not 0 <= sequence <= 0xFF:
        raise ValueError(f"sequence: expected 0..255, got {sequence}")
    payload = bytes([command.cmd3, command.cmd2]) + data
    if len(payload) > 0xFFFF:
        raise ValueError(f"data: expected at most {0xFFFF - 2} bytes, got {len(data)}")
    flags = (FLAG_READ if read else 0) | (FLAG_REPLY if (reply or read) else 0)
    header = bytes([flags, sequence, len(payload) & 0xFF, len(payload) >> 8])
    chunks = [header + payload[:_FIRST_PAYLOAD]]
    rest = payload[_FIRST_PAYLOAD:]
    chunks += [rest[i:i + REPORT_SIZE] for i in range(0, len(rest), REPORT_SIZE)]
    return [b"\x00" + c.ljust(REPORT_SIZE, b"\x00") for c in chunks]


@dataclass(frozen=True)
class Reply:
    """A decoded reply: its flags, sequence byte and data."""

    flags: int
    sequence: int
    data: bytes

    @property
    def error(self) -> bool:
        return bool(self.flags & FLAG_ERROR)


def decode_reply_header(report: bytes) -> tuple[int, int, int]:
    """(flags, sequence, length) of the first report of a reply (64 bytes, no report ID)."""
    report = bytes(report)
    if len(report) < 4:
        raise DLPC350ProtocolError(f"reply: expected a {REPORT_SIZE}-byte report, got {len(report)} bytes")
    return report[0], report[1], report[2] | (report[3] << 8)


# ---------------------------------------------------------------- parameters


class DisplayMode(enum.IntEnum):
    video = 0  #: video mode: the video port's image, with the controller's image processing
    pattern = 1  #: pattern display mode: bit planes of 912 x 1140 images, processing bypassed


class InputSource(enum.IntEnum):
    parallel = 0  #: the 24/30-bit parallel (video) port
    test_pattern = 1
    flash = 2
    fpd_link = 3


class PortWidth(enum.IntEnum):
    bits_30 = 0
    bits_24 = 1
    bits_20 = 2
    bits_16 = 3
    bits_10 = 4
    bits_8 = 5


class PatternSource(str, enum.Enum):
    """Where pattern display mode takes its images from (command 0x1A 0x22)."""

    video = "video"  #: streamed through the video port (the host shows the packed frame on HDMI)
    flash = "flash"  #: images stored in the projector's flash

    @property
    def code(self) -> int:
        return 0 if self is PatternSource.video else 3


class PatternTriggerMode(enum.IntEnum):
    vsync = 0  #: mode 0: the video port's VSYNC starts each frame's patterns
    internal_or_external = 1  #: mode 1: the internal timer, or TRIG_IN_1/TRIG_IN_2
    trig_in_alternate = 2  #: mode 2: TRIG_IN_1 alternates two patterns, TRIG_IN_2 advances
    variable_exposure = 3  #: mode 3: as mode 1, per-pattern exposure
    variable_exposure_vsync = 4  #: mode 4: as mode 0, per-pattern exposure


class LutTrigger(enum.IntEnum):
    """What starts a pattern (LUT entry bits 1..0)."""

    internal = 0
    external_positive = 1  #: rising edge of TRIG_IN_1 (in VSYNC mode: the frame's VSYNC)
    external_negative = 2
    none = 3  #: continue from the previous pattern


class Leds(enum.IntEnum):
    """LEDs lit during a pattern (LUT entry bits 14..12: b0 red, b1 green, b2 blue)."""

    none = 0
    red = 1
    green = 2
    yellow = 3
    blue = 4
    magenta = 5
    cyan = 6
    white = 7


class SequenceAction(enum.IntEnum):
    """Pattern display start/stop (command 0x1A 0x24)."""

    stop = 0  #: the next start begins at the first pattern
    pause = 1  #: the next start re-shows the current pattern
    start = 2


@dataclass(frozen=True)
class PatternLutEntry:
    """One entry of the pattern LUT (DLPU010 pattern display LUT definition; 3 bytes, little-endian).

    bits 1..0 trigger, 7..2 pattern number, 11..8 bit depth, 14..12 LEDs, 16 invert,
    17 insert black, 18 buffer swap, 19 trigger out shared with the previous pattern.
    """

    trigger: LutTrigger
    pattern_number: int
    bit_depth: int
    leds: Leds = Leds.white
    invert: bool = False
    insert_black: bool = False
    buffer_swap: bool = False
    trigger_out_previous: bool = False

    def __post_init__(self):
        if not 0 <= self.pattern_number <= 0x3F:
            raise ValueError(f"pattern_number: expected 0..63, got {self.pattern_number}")
        if not 1 <= self.bit_depth <= 8:
            raise ValueError(f"bit_depth: expected 1..8, got {self.bit_depth}")

    @property
    def word(self) -> int:
        w = int(self.trigger) | (self.pattern_number << 2) | (self.bit_depth << 8) | (int(self.leds) << 12)
        w |= (self.invert << 16) | (self.insert_black << 17) | (self.buffer_swap << 18)
        return w | (self.trigger_out_previous << 19)

    def to_bytes(self) -> bytes:
        return self.word.to_bytes(3, "little")

    @classmethod
    def from_bytes(cls, raw: bytes) -> "PatternLutEntry":
        if len(raw) != 3:
            raise ValueError(f"raw: expected 3 bytes, got {len(raw)}")
        w = int.from_bytes(raw, "little")
        return cls(trigger=LutTrigger(w & 3), pattern_number=(w >> 2) & 0x3F, bit_depth=(w >> 8) & 0xF,
                   leds=Leds((w >> 12) & 7), invert=bool(w & (1 << 16)), insert_black=bool(w & (1 << 17)),
                   buffer_swap=bool(w & (1 << 18)), trigger_out_previous=bool(w & (1 << 19)))


def _delay_code(delay_us: float, name: str) -> int:
    code = _DELAY_ZERO + round(float(delay_us) / _DELAY_STEP_US)
    if not 0 <= code <= _DELAY_MAX:
        lo, hi = -_DELAY_ZERO * _DELAY_STEP_US, (_DELAY_MAX - _DELAY_ZERO) * _DELAY_STEP_US
        raise ValueError(f"{name}: expected {lo:.2f}..{hi:.3f} µs (107.2 ns steps), got {delay_us}")
    return code


@dataclass(frozen=True)
class TriggerOutput:
    """Polarity and edge delays of TRIG_OUT_1 or TRIG_OUT_2 (relative to the pattern on the DMD).

    The delays go in 107.2 ns steps from -20.05 µs to +2.787 µs; TRIG_OUT_2 has
    no falling-edge delay.
    """

    inverted: bool = False  #: active low
    rising_delay_us: float = 0.0
    falling_delay_us: float = 0.0

    def __post_init__(self):
        _delay_code(self.rising_delay_us, "rising_delay_us")
        _delay_code(self.falling_delay_us, "falling_delay_us")

    def to_bytes(self, output: int) -> bytes:
        """The command data for TRIG_OUT_``output`` (1: 3 bytes, 2: 2 bytes)."""
        raw = bytes([int(self.inverted), _delay_code(self.rising_delay_us, "rising_delay_us")])
        if output == 1:
            return raw + bytes([_delay_code(self.falling_delay_us, "falling_delay_us")])
        if output == 2:
            return raw
        raise ValueError(f"output: expected 1 or 2, got {output}")

    @classmethod
    def from_bytes(cls, raw: bytes) -> "TriggerOutput":
        falling = raw[2] if len(raw) > 2 else _DELAY_ZERO
        return cls(inverted=bool(raw[0]), rising_delay_us=(raw[1] - _DELAY_ZERO) * _DELAY_STEP_US,
                   falling_delay_us=(falling - _DELAY_ZERO) * _DELAY_STEP_US)


@dataclass(frozen=True)
class LutControl:
    """Pattern display LUT control (command 0x1A 0x31; the counts are sent minus one)."""

    n_entries: int  #: LUT entries, 1..128
    repeat: bool
    n_patterns_trigger_out2: int  #: patterns per TRIG_OUT_2 pulse, 1..256
    n_images: int  #: image index LUT entries (flash source), 1..64

    def __post_init__(self):
        for name, value, hi in (("n_entries", self.n_entries, 128),
                                ("n_patterns_trigger_out2", self.n_patterns_trigger_out2, 256),
                                ("n_images", self.n_images, 64)):
            if not 1 <= value <= hi:
                raise ValueError(f"{name}: expected 1..{hi}, got {value}")

    def to_bytes(self) -> bytes:
        return bytes([self.n_entries - 1, int(self.repeat), self.n_patterns_trigger_out2 - 1, self.n_images - 1])

    @classmethod
    def from_bytes(cls, raw: bytes) -> "LutControl":
        return cls(raw[0] + 1, bool(raw[1]), raw[2] + 1, raw[3] + 1)


@dataclass(frozen=True)
class HardwareStatus:
    """Hardware status (command 0x1A 0x0A), decoded."""

    raw: int

    @property
    def initialized(self) -> bool:
        """bit 0: internal initialization succeeded."""
        return bool(self.raw & 0x01)

    @property
    def incompatible_controller_or_dmd(self) -> bool:
        """bit 1: the controller and the DMD don't match."""
        return bool(self.raw & 0x02)

    @property
    def dmd_reset_controller_error(self) -> bool:
        """bit 2: multiple overlapping bias or reset operations accessing the same DMD block."""
        return bool(self.raw & 0x04)

    @property
    def forced_swap_error(self) -> bool:
        """bit 3"""
        return bool(self.raw & 0x08)

    @property
    def sequencer_abort(self) -> bool:
        """bit 6: the sequencer detected an error condition that caused an abort."""
        return bool(self.raw & 0x40)

    @property
    def sequencer_error(self) -> bool:
        """bit 7"""
        return bool(self.raw & 0x80)

    @property
    def errors(self) -> list[str]:
        out = []
        if not self.initialized:
            out.append("internal initialization error")
        if self.incompatible_controller_or_dmd:
            out.append("incompatible controller or DMD")
        if self.dmd_reset_controller_error:
            out.append("DMD reset controller error (overlapping bias or reset operations on one DMD block)")
        if self.forced_swap_error:
            out.append("forced swap error")
        if self.sequencer_abort:
            out.append("sequencer abort (the sequencer detected an error condition)")
        if self.sequencer_error:
            out.append("sequencer error")
        return out


@dataclass(frozen=True)
class SystemStatus:
    """System status (command 0x1A 0x0B), decoded."""

    raw: int

    @property
    def memory_test_passed(self) -> bool:
        """bit 0: internal memory test passed."""
        return bool(self.raw & 0x01)

    @property
    def errors(self) -> list[str]:
        return [] if self.memory_test_passed else ["internal memory test failed"]


@dataclass(frozen=True)
class MainStatus:
    """Main status (command 0x1A 0x0C), decoded."""

    raw: int

    @property
    def dmd_parked(self) -> bool:
        """bit 0: the DMD micromirrors are parked."""
        return bool(self.raw & 0x01)

    @property
    def sequencer_running(self) -> bool:
        """bit 1: the sequencer is running normally."""
        return bool(self.raw & 0x02)

    @property
    def buffer_frozen(self) -> bool:
        """bit 2: the frame buffer is frozen (no buffer swaps)."""
        return bool(self.raw & 0x04)

    @property
    def gamma_correction(self) -> bool:
        """bit 3: gamma correction enabled."""
        return bool(self.raw & 0x08)


@dataclass(frozen=True)
class Status:
    """The three status bytes together."""

    hardware: HardwareStatus
    system: SystemStatus
    main: MainStatus

    @property
    def errors(self) -> list[str]:
        return self.hardware.errors + self.system.errors

    def summary(self) -> str:
        m = self.main
        state = [("sequencer running" if m.sequencer_running else "sequencer stopped"),
                 ("DMD parked" if m.dmd_parked else "DMD not parked"),
                 ("buffer frozen" if m.buffer_frozen else "buffer not frozen")]
        errors = "; ".join(self.errors) or "no errors"
        return f"{', '.join(state)}; {errors} (hardware 0x{self.hardware.raw:02X}, system 0x{self.system.raw:02X}, " \
               f"main 0x{m.raw:02X})"


@dataclass(frozen=True)
class ValidationResult:
    """Result of the pattern LUT validation (command 0x1A 0x1A read, bit 7 clear)."""

    raw: int

    _BITS = ((0x01, "the exposure or frame period settings are invalid"),
             (0x02, "the pattern numbers in the LUT are invalid"),
             (0x04, "continuous trigger out 1 request or overlapping black sectors"),
             (0x08, "post vector not inserted before an externally triggered vector"),
             (0x10, "frame period and exposure differ by less than 230 µs"))

    @property
    def ok(self) -> bool:
        return (self.raw & 0x1F) == 0

    @property
    def problems(self) -> list[str]:
        return [text for bit, text in self._BITS if self.raw & bit]


# ---------------------------------------------------------------- transports


@runtime_checkable
class HidTransport(Protocol):
    """Moves 64-byte HID reports to and from one device."""

    @property
    def description(self) -> str:
        """Which device, for messages."""
        ...

    @property
    def is_open(self) -> bool: ...

    def open(self) -> None:
        """Open the device; :class:`DeviceNotFound` or :class:`DevicePermissionError` say why not."""
        ...

    def close(self) -> None: ...

    def write(self, report: bytes) -> None:
        """Send one output report (65 bytes: report ID 0 + 64); :class:`DeviceDisconnected` if it's gone."""
        ...

    def read(self, timeout_s: float) -> bytes | None:
        """The next input report (64 bytes), or None when nothing came within ``timeout_s``."""
        ...

    def reset(self) -> None:
        """Reset the device's USB port (it re-enumerates); the transport is closed afterwards."""
        ...


# hidapi's libusb backend names a device "bus:address:interface" in hex, e.g. b"0001:000a:00"
_LIBUSB_PATH = re.compile(rb"^([0-9a-fA-F]{4}):([0-9a-fA-F]{4}):([0-9a-fA-F]{2})$")


class HidapiTransport:
    """The DLPC350's HID interface through hidapi (the ``hidapi`` package: ``pip install hidapi``).

    Parameters
    ----------
    vendor_id, product_id : USB ids (default the DLPC350's 0x0451:0x6401).
    serial : USB serial number to choose one projector of several; None takes the first.
    module : the ``hid`` module (for tests); default imported when opening.
    """

    def __init__(self, vendor_id: int = VENDOR_ID, product_id: int = PRODUCT_ID, serial: str | None = None,
                 module=None):
        self.vendor_id, self.product_id, self.serial = int(vendor_id), int(product_id), serial
        self._module = module
        self._device = None
        self._info: dict | None = None

    @property
    def description(self) -> str:
        s = f" serial {self.serial}" if self.serial else ""
        return f"DLPC350 (USB {self.vendor_id:04x}:{self.product_id:04x}{s})"

    @property
    def is_open(self) -> bool:
        return self._device is not None

    def _hid(self):
        if self._module is None:
            try:
                import hid  # noqa: PLC0415 (optional dependency)
            except ImportError as exc:
                raise MissingBackend("DLPC350: the hidapi package is missing: pip install 'facetrack[dlpc350]' "
                                     "(or pip install hidapi)") from exc
            self._module = hid
        return self._module

    def open(self) -> None:
        if self._device is not None:
            return
        hid = self._hid()
        found = list(hid.enumerate(self.vendor_id, self.product_id))
        # the LightCrafter 4500's command interface is interface 0
        found = [d for d in found if d.get("interface_number", 0) in (0, -1)] or found
        candidates = [d for d in found if not self.serial or (d.get("serial_number") or "") == self.serial]
        if not candidates:
            others = ", ".join(sorted(str(d.get("serial_number") or "?") for d in found))
            where = f"; projectors found: serial {others}" if others else \
                ". Is the LightCrafter 4500 powered and its USB cable plugged in? `rig devices` lists the USB " \
                "devices this machine sees"
            raise DeviceNotFound(f"{self.description}: not found{where}")
        info = candidates[0]
        try:
            if hasattr(hid, "device"):  # cython-hidapi
                device = hid.device()
                device.open_path(info["path"])
            else:  # the ctypes "hid" package
                device = hid.Device(path=info["path"])
        except (OSError, IOError) as exc:
            raise _open_failure(self.description, info.get("path", b""), exc) from exc
        self._device, self._info = device, info

    def close(self) -> None:
        device, self._device = self._device, None
        if device is not None:
            device.close()

    def _require(self):
        if self._device is None:
            raise DeviceDisconnected(f"{self.description}: not open")
        return self._device

    def write(self, report: bytes) -> None:
        device = self._require()
        try:
            n = device.write(bytes(report))
        except (OSError, IOError, ValueError) as exc:
            self.close()
            raise DeviceDisconnected(f"{self.description}: write failed ({exc}); was it unplugged?") from exc
        if n is not None and n < 0:
            self.close()
            raise DeviceDisconnected(f"{self.description}: write failed; was it unplugged?")

    def read(self, timeout_s: float) -> bytes | None:
        device = self._require()
        ms = max(1, int(math.ceil(timeout_s * 1000)))
        try:
            data = device.read(REPORT_SIZE, ms)  # both hidapi bindings: (max_length, timeout in ms)
        except (OSError, IOError, ValueError) as exc:
            self.close()
            raise DeviceDisconnected(f"{self.description}: read failed ({exc}); was it unplugged?") from exc
        if not data:
            return None
        return bytes(data)

    def reset(self) -> None:
        from rig.hardware.usb import reset_usb_device  # noqa: PLC0415 (pyusb is optional)

        self.close()
        reset_usb_device(self.vendor_id, self.product_id, serial=self.serial)


def _open_failure(description: str, path, exc: Exception) -> DeviceError:
    """The error for a device that enumerates but won't open: permissions, or busy."""
    from rig.hardware.usb import node_access  # noqa: PLC0415

    path = path if isinstance(path, bytes) else str(path).encode()
    nodes = []
    m = _LIBUSB_PATH.match(path)
    if m:
        nodes.append(f"/dev/bus/usb/{int(m.group(1), 16):03d}/{int(m.group(2), 16):03d}")
    elif path.startswith(b"/dev/"):
        nodes.append(path.decode(errors="replace"))
    denied = [n for n in nodes if node_access(n).exists and not node_access(n).read_write]
    if denied:
        return DevicePermissionError(f"{description}: permission denied on {', '.join(denied)}: {UDEV_HINT}")
    if isinstance(exc, PermissionError) or "ermission" in str(exc):
        return DevicePermissionError(f"{description}: permission denied: {UDEV_HINT}")
    return DeviceError(f"{description}: could not open it ({exc}). Another program (TI's LightCrafter GUI, "
                       f"another rig process) may hold it; if not, this user may lack access: {UDEV_HINT}")


class FakeHidTransport:
    """A transport without hardware, for tests and dry runs.

    It records every output report in :attr:`written`. Replies come from
    ``device`` (an object with ``handle(report) -> list of reports`` and
    ``reset()``, such as :class:`rig.hardware.dlpc350_emulator.EmulatedDLPC350`)
    or, without one, from :meth:`queue_reply`. Faults: ``present=False`` (not
    plugged in), ``permitted=False`` (no access), :meth:`unplug`,
    :meth:`replug`, and a device that stops answering.
    """

    def __init__(self, device=None, *, present: bool = True, permitted: bool = True, serial: str | None = None):
        self.device = device
        self.present, self.permitted, self.serial = present, permitted, serial
        self.written: list[bytes] = []
        self.resets = 0
        self.opens = 0
        self._queued: deque[bytes] = deque()
        self._open = False

    @property
    def description(self) -> str:
        s = f" serial {self.serial}" if self.serial else ""
        return f"DLPC350 (USB {VENDOR_ID:04x}:{PRODUCT_ID:04x}{s}, fake)"

    @property
    def is_open(self) -> bool:
        return self._open

    def open(self) -> None:
        if not self.present:
            raise DeviceNotFound(
                f"{self.description}: not found. Is the LightCrafter 4500 powered and its USB cable plugged in? "
                "`rig devices` lists the USB devices this machine sees")
        if not self.permitted:
            raise DevicePermissionError(f"{self.description}: permission denied on /dev/bus/usb/001/002: {UDEV_HINT}")
        self._open = True
        self.opens += 1

    def close(self) -> None:
        self._open = False

    def unplug(self) -> None:
        """The cable is pulled: I/O fails and the device can't be opened until :meth:`replug`."""
        self.present = False
        self._open = False

    def replug(self) -> None:
        self.present = True
        if self.device is not None and hasattr(self.device, "power_on"):
            self.device.power_on()

    def queue_reply(self, report: bytes) -> None:
        """Answer the next read with ``report`` (64 bytes, or shorter, zero-padded)."""
        self._queued.append(bytes(report).ljust(REPORT_SIZE, b"\x00"))

    def write(self, report: bytes) -> None:
        if not self._open:
            raise DeviceDisconnected(f"{self.description}: not open (unplugged?)")
        report = bytes(report)
        if len(report) != REPORT_SIZE + 1 or report[0] != 0:
            raise DLPC350ProtocolError(f"report: expected {REPORT_SIZE + 1} bytes starting with report ID 0, "
                                       f"got {len(report)} bytes starting with {report[:1].hex()}")
        self.written.append(report)
        if self.device is not None:
            for r in self.device.handle(report[1:]):
                self._queued.append(bytes(r).ljust(REPORT_SIZE, b"\x00"))

    def read(self, timeout_s: float) -> bytes | None:
        if not self._open:
            raise DeviceDisconnected(f"{self.description}: not open (unplugged?)")
        return self._queued.popleft() if self._queued else None

    def reset(self) -> None:
        if not self.present:
            raise DeviceNotFound(f"{self.description}: not found, nothing to reset")
        self.resets += 1
        self._open = False
        self._queued.clear()
        if self.device is not None:
            self.device.reset()


# ---------------------------------------------------------------- command layer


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


# ---------------------------------------------------------------- the projector


def pattern_lut(n_patterns: int, *, bit_depth: int, leds: Leds, trigger: LutTrigger, frame_trigger: LutTrigger,
                insert_black: bool) -> list[PatternLutEntry]:
    """The LUT for ``n_patterns`` 8- or 7-bit patterns packed three to a 24-bit frame (G, R, B planes).

    The first pattern of each frame swaps the buffer (a new image) and is started by ``frame_trigger``;
    the others by ``trigger``. Each pattern has its own trigger-out pulse.
    """
    if bit_depth not in (7, 8):
        raise ValueError(f"bit_depth: expected 7 or 8, got {bit_depth}")
    out = []
    for k in range(n_patterns):
        first = k % 3 == 0
        out.append(PatternLutEntry(trigger=frame_trigger if first else trigger, pattern_number=k % 3,
                                   bit_depth=bit_depth, leds=leds, insert_black=insert_black, buffer_swap=first))
    return out


@dataclass
class _Loaded:
    patterns: np.ndarray
    sequence: PatternSequence
    frames: list = field(default_factory=list)


class DLPC350Projector(ContextDevice):
    """The LightCrafter 4500 as a :class:`rig.devices.Projector`.

    Pattern mode with one LUT entry per pattern: three 8-bit (or 7-bit)
    patterns per 24-bit frame, in G, R, B order, each with its own TRIG_OUT_1
    pulse (wire it to the camera's trigger input); TRIG_OUT_2 pulses at the
    start of each sequence.

    Sources:

    - ``flash`` (default): the packed frames must already be in the
      projector's flash at ``flash_images`` (one index per 3 patterns; write
      the frame with ``rig patterns --dlpc350 FRAME.png`` and store it with
      TI's LightCrafter 4500 GUI). :meth:`configure` can't read the images
      back, so it can't check that they are the patterns given. Internal
      trigger mode runs on the controller's timer every ``period_us``;
      software mode starts each pattern on a rising edge of TRIG_IN_1, which
      ``trigger_in`` (a callable that pulses it, e.g. a GPIO line) must drive.
    - ``video``: the host shows the packed frame on the projector's video
      port through ``video_output`` (:class:`rig.hardware.display.VideoOutput`,
      912 x 1140 at its refresh rate); the patterns follow each frame's
      VSYNC, ``period_us`` apart. Software trigger mode isn't possible here.

    Parameters
    ----------
    transport : HidTransport (default :class:`HidapiTransport` for the first, or ``serial``, projector).
    source : PatternSource
    flash_images : flash image indices, one per frame of 3 patterns (flash source).
    bit_depth : 8 or 7 bits per pattern (7 allows exposures down to 4500 µs).
    leds : Leds lit during the patterns.
    trigger_out1, trigger_out2 : TriggerOutput polarity and delays.
    video_output : VideoOutput for the video source.
    trigger_in : callable pulsing TRIG_IN_1, for software trigger mode (flash source).
    timeout_s : reply timeout of each USB command.
    auto_recover : when the controller stops answering, reset its USB port,
        reconnect, reload the configuration and retry, once.
    sleep : callable(seconds), for polling.
    """

    def __init__(self, transport: HidTransport | None = None, *, source: PatternSource = PatternSource.flash,
                 flash_images: Sequence[int] = (0,), bit_depth: int = 8, leds: Leds = Leds.white,
                 trigger_out1: TriggerOutput | None = None, trigger_out2: TriggerOutput | None = None,
                 video_output=None, trigger_in: Callable[[], None] | None = None, serial: str | None = None,
                 timeout_s: float = 2.0, validation_timeout_s: float = 5.0, auto_recover: bool = True,
                 sleep: Callable[[float], None] = time.sleep):
        if transport is None:
            transport = HidapiTransport(serial=serial)
        self.source = PatternSource(source)
        if bit_depth not in (7, 8):
            raise ValueError(f"bit_depth: expected 7 or 8, got {bit_depth}")
        self.bit_depth = int(bit_depth)
        self.leds = Leds(leds)
        self.flash_images = tuple(int(i) for i in flash_images)
        if self.source is PatternSource.flash and not (1 <= len(self.flash_images) <= 64
                                                       and all(0 <= i <= 255 for i in self.flash_images)):
            raise ValueError(f"flash_images: expected 1..64 flash image indices 0..255, got {list(flash_images)}")
        if self.source is PatternSource.video and video_output is None:
            raise ValueError("video_output: the video source needs a VideoOutput that shows the packed frame on "
                             "the projector's video port")
        self.trigger_out1 = trigger_out1 or TriggerOutput()
        self.trigger_out2 = trigger_out2 or TriggerOutput()
        self.video_output = video_output
        self.trigger_in = trigger_in
        self.validation_timeout_s = float(validation_timeout_s)
        self.auto_recover = bool(auto_recover)
        self._sleep = sleep
        self.controller = DLPC350(transport, timeout_s=timeout_s, sleep=sleep)
        self._loaded: _Loaded | None = None
        self._running = False
        self._connected = False
        self.last_validation: ValidationResult | None = None
        self.recoveries = 0

    # -- Projector interface

    @property
    def size(self) -> tuple[int, int]:
        return DMD_SIZE

    @property
    def is_connected(self) -> bool:
        return self._connected and self.controller.is_open

    @property
    def is_running(self) -> bool:
        return self._running

    @property
    def patterns(self) -> np.ndarray | None:
        """(N, 1140, 912) uint8, the loaded sequence (read-only), or None."""
        return None if self._loaded is None else self._loaded.patterns

    @property
    def description(self) -> str:
        return self.controller.transport.description

    def connect(self) -> None:
        """Open the USB connection, wake the projector from standby and check its status."""
        if self.is_connected:
            return
        self.controller.open()
        self._connected = True
        try:
            self._wake()
            status = self.controller.status()
            if status.errors:
                raise DeviceError(f"{self.description}: reports {'; '.join(status.errors)} "
                                  f"({status.summary()}); power-cycle the projector")
        except BaseException:
            self._connected = False
            self.controller.close()
            raise

    def _wake(self) -> None:
        if not self.controller.standby():
            return
        self.controller.set_standby(False)
        for _ in range(100):  # TI's GUI allows about 2 s to leave standby
            self._sleep(0.05)
            if not self.controller.standby():
                return
        raise DeviceTimeout(f"{self.description}: still in standby 5 s after asking it to wake up")

    def close(self) -> None:
        """Stop the sequence (if running) and close the connection, even if stopping fails."""
        try:
            if self._running and self.controller.is_open:
                self.controller.pattern_display(SequenceAction.stop)
        finally:
            self._running = False
            self._connected = False
            self.controller.close()

    def _require(self, what: str) -> None:
        if not self.is_connected:
            raise DeviceError(f"projector: {what} needs a connected projector, call connect() first")

    def configure(self, patterns: np.ndarray, sequence: PatternSequence | None = None) -> None:
        """Load the pattern sequence: (N, 1140, 912) uint8 in projection order, and its timing."""
        self._require("configure()")
        if self._running:
            raise DeviceError("projector: configure() while running, call stop() first")
        sequence = PatternSequence() if sequence is None else sequence
        if not isinstance(sequence, PatternSequence):
            raise TypeError(f"sequence: expected a PatternSequence, got {type(sequence).__name__}")
        p = np.asarray(patterns)
        if p.ndim == 2:
            p = p[None]
        w, h = self.size
        capacity = 3 * (len(self.flash_images) if self.source is PatternSource.flash else 1)
        if p.ndim != 3 or p.shape[1:] != (h, w) or p.dtype != np.uint8 or not 1 <= len(p) <= capacity:
            raise ValueError(f"patterns: expected (N, {h}, {w}) uint8 with 1 <= N <= {capacity} "
                             f"({self.source.value} source), got {p.shape} {p.dtype}")
        self._check_timing(len(p), sequence)
        p = p.copy()
        p.setflags(write=False)
        loaded = _Loaded(p, sequence, [self._frame(p[i:i + 3]) for i in range(0, len(p), 3)])
        self._with_recovery(lambda: self._program(loaded))
        self._loaded = loaded

    def _frame(self, group: np.ndarray) -> np.ndarray:
        full = np.zeros((3,) + group.shape[1:], np.uint8)
        full[:len(group)] = group
        frame = pack_dlpc350(full)
        frame.setflags(write=False)
        return frame

    def _check_timing(self, n: int, seq: PatternSequence) -> None:
        minimum = MIN_EXPOSURE_US[self.bit_depth]
        if seq.exposure_us < minimum:
            raise ValueError(f"sequence.exposure_us: the DLPC350 shows {self.bit_depth}-bit patterns for at least "
                             f"{minimum} µs, got {seq.exposure_us}")
        if seq.exposure_us != seq.period_us and seq.period_us - seq.exposure_us < BLACK_FILL_US:
            raise ValueError(f"sequence.exposure_us: expected equal to period_us ({seq.period_us}) or at most "
                             f"period_us - {BLACK_FILL_US} µs (black fill), got {seq.exposure_us}")
        if self.source is PatternSource.video:
            if seq.trigger_mode is TriggerMode.software:
                raise ValueError("sequence.trigger_mode: software triggers need the flash source (TRIG_IN_1); "
                                 "from the video port the patterns follow VSYNC")
            frame_us = getattr(self.video_output, "frame_period_us", None)
            if frame_us is not None and n * seq.period_us > frame_us:
                raise ValueError(f"sequence.period_us: {n} patterns of {seq.period_us} µs don't fit one video frame "
                                 f"of {frame_us:g} µs")
        elif seq.trigger_mode is TriggerMode.software and self.trigger_in is None:
            raise ValueError("sequence.trigger_mode: software triggers come in on TRIG_IN_1; give the projector a "
                             "trigger_in callable that pulses it, or use the internal trigger mode")

    def _program(self, loaded: _Loaded) -> None:
        """Send the whole pattern-mode setup, in the guide's order, and validate it."""
        c = self.controller
        seq = loaded.sequence
        n = len(loaded.patterns)
        c.pattern_display(SequenceAction.stop)
        c.set_display_mode(DisplayMode.pattern)
        for _ in range(20):  # TI's GUI polls the mode after switching it
            if c.display_mode() is DisplayMode.pattern:
                break
            self._sleep(0.05)
        else:
            raise DeviceError(f"{self.description}: still in video mode 1 s after switching to pattern display mode")
        if self.source is PatternSource.video:
            c.set_input_source(InputSource.parallel, PortWidth.bits_24)
            self.video_output.show(loaded.frames[0])
            mode, frame_trigger, trigger = PatternTriggerMode.vsync, LutTrigger.external_positive, LutTrigger.none
        elif seq.trigger_mode is TriggerMode.software:
            mode, frame_trigger = PatternTriggerMode.internal_or_external, LutTrigger.external_positive
            trigger = LutTrigger.external_positive
        else:
            mode, frame_trigger, trigger = (PatternTriggerMode.internal_or_external, LutTrigger.internal,
                                            LutTrigger.internal)
        c.set_pattern_source(self.source)
        n_images = len(loaded.frames) if self.source is PatternSource.flash else 1
        c.set_lut_control(LutControl(n_entries=n, repeat=seq.repeat, n_patterns_trigger_out2=n, n_images=n_images))
        c.set_trigger_mode(mode)
        c.set_exposure_period(seq.exposure_us, seq.period_us)
        if self.source is PatternSource.flash:
            c.write_image_lut(self.flash_images[:n_images])
        c.write_pattern_lut(pattern_lut(n, bit_depth=self.bit_depth, leds=self.leds, trigger=trigger,
                                        frame_trigger=frame_trigger, insert_black=seq.exposure_us < seq.period_us))
        c.set_trigger_output(1, self.trigger_out1)
        c.set_trigger_output(2, self.trigger_out2)
        result = c.validate(timeout_s=self.validation_timeout_s)
        self.last_validation = result
        if not result.ok:
            raise DeviceError(f"{self.description}: the controller rejected the pattern sequence: "
                              f"{'; '.join(result.problems)} (validation 0x{result.raw:02X})")

    def start(self) -> None:
        """Start the sequence (internal mode) or arm it for TRIG_IN_1 pulses (software mode)."""
        self._require("start()")
        if self._loaded is None:
            raise DeviceError("projector: start() before configure()")
        if self._running:
            raise DeviceError("projector: start() while already running")
        self._with_recovery(self._start)
        self._running = True

    def _start(self) -> None:
        # the first start after leaving video mode can go unheeded (pycrafter4500 sends two): one more try
        for _ in range(2):
            self.controller.pattern_display(SequenceAction.start)
            for _ in range(10):
                if self.controller.main_status().sequencer_running:
                    return
                self._sleep(0.01)
        full = self.controller.status()
        raise DeviceError(f"{self.description}: the sequencer did not start ({full.summary()})")

    def stop(self) -> None:
        self._require("stop()")
        if self._running:
            self._with_recovery(lambda: self.controller.pattern_display(SequenceAction.stop))
        self._running = False

    def pause(self) -> None:
        """Pause the sequence; :meth:`start` resumes it at the current pattern."""
        self._require("pause()")
        if not self._running:
            raise DeviceError("projector: pause() needs a started projector")
        self.controller.pattern_display(SequenceAction.pause)
        self._running = False

    def trigger(self) -> None:
        """Show the next pattern now (software trigger mode: pulses TRIG_IN_1 through ``trigger_in``)."""
        self._require("trigger()")
        if not self._running:
            raise DeviceError("projector: trigger() needs a started projector")
        mode = self._loaded.sequence.trigger_mode
        if mode is not TriggerMode.software:
            raise DeviceError(f"projector: trigger() in {mode.value} mode, configure trigger_mode=software")
        self.trigger_in()

    def status(self) -> Status:
        self._require("status()")
        return self.controller.status()

    # -- recovery

    def recover(self) -> None:
        """Reset the projector's USB port, reconnect and reload the configuration.

        For the known LightCrafter 4500 fault where the controller stops
        answering USB commands until its port is reset.
        """
        was_running = self._running
        self._running = False
        self.controller.transport.reset()
        self.recoveries += 1
        attempts = 100
        for attempt in range(attempts):
            try:
                self.controller.open()
                break
            except DeviceNotFound:
                if attempt + 1 == attempts:
                    raise
                self._sleep(0.1)  # re-enumeration after a port reset takes about a second
        self._connected = True
        self._wake()
        if self._loaded is not None:
            self._program(self._loaded)
            if was_running:
                self._start()
                self._running = True

    def _with_recovery(self, action: Callable[[], None]) -> None:
        try:
            action()
        except DeviceTimeout:
            if not self.auto_recover:
                raise
            self.recover()
            action()
