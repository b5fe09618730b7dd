"""The DLPC350's settings as the commands carry them: the enums, the pattern LUT entry, the
trigger outputs and the LUT control (DLPU010 parameter layouts, as TI's ``dlpc350_api.cpp`` packs them).

The DLPC350 shows one 24-bit frame (912 x 1140, from its flash or from the
video port) as a sequence of bit planes. Three 8-bit patterns take the green,
red and blue planes in that order (pattern numbers 0, 1, 2 of the pattern
LUT; :func:`rig.patterns.pack_dlpc350` packs them).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["DMD_SIZE", "MIN_EXPOSURE_US", "BLACK_FILL_US", "DisplayMode", "InputSource", "PortWidth", "PatternSource",
           "PatternTriggerMode", "LutTrigger", "Leds", "SequenceAction", "PatternLutEntry", "TriggerOutput",
           "LutControl"]

DMD_SIZE = (912, 1140)  #: (width, height) of the DLP4500 DMD in pattern mode, pixels

#: Shortest exposure of a pattern of each bit depth, µs (DLPU010, pattern display exposure).
MIN_EXPOSURE_US = {1: 235, 2: 700, 3: 1570, 4: 1700, 5: 2000, 6: 2500, 7: 4500, 8: 8333}
#: A pattern shorter than its period needs a black fill of at least this long, µs.
BLACK_FILL_US = 230

#: TRIG_OUT delay codes: 0x00 = -20.05 µs, 0xBB = 0, 107.2 ns per step, up to 0xD5 = +2.787 µs.
_DELAY_STEP_US = 0.1072
_DELAY_ZERO = 0xBB
_DELAY_MAX = 0xD5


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
