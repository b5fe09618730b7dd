"""The LightCrafter 4500 as a :class:`rig.devices.Projector`: pattern mode, one LUT entry per pattern.

Three 8-bit patterns take the green, red and blue planes of one 24-bit frame
(pattern numbers 0, 1, 2 of the pattern LUT). Each pattern has its own LUT
entry, so TRIG_OUT_1 pulses at the start of every pattern; TRIG_OUT_2 pulses
once per sequence.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from rig.devices import ContextDevice, DeviceError, DeviceTimeout, PatternSequence, ProjectorLost, TriggerMode
from rig.hardware.dlpc350.client import DLPC350
from rig.hardware.dlpc350.registers import (
    BLACK_FILL_US,
    DMD_SIZE,
    MIN_EXPOSURE_US,
    DisplayMode,
    InputSource,
    Leds,
    LutControl,
    LutTrigger,
    PatternLutEntry,
    PatternSource,
    PatternTriggerMode,
    PortWidth,
    SequenceAction,
    TriggerOutput,
)
from rig.hardware.dlpc350.status import Status, ValidationResult
from rig.hardware.dlpc350.transport import HidapiTransport, HidTransport
from rig.hardware.dlpc350.framing import DLPC350ProtocolError
from rig.hardware.errors import DeviceDisconnected, DeviceNotFound, DevicePermissionError, MissingBackend
from rig.patterns import pack_dlpc350

__all__ = ["DLPC350Projector", "pattern_lut"]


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
    auto_recover : when the controller stops answering a command, reset its USB port,
        reconnect, reload the configuration and retry, once.
    max_resets : USB port resets :meth:`recover` tries before it gives up (:class:`ProjectorLost`).
    sleep : callable(seconds), for polling.

    It is a :class:`rig.devices.RecoverableProjector`: :meth:`responding` asks
    the controller whether it still answers and runs its sequence, and
    :meth:`recover` brings it back (the capture loop does both when a trigger
    is missed).
    """

    def __init__(self, transport: HidTransport | None = None, *, source: PatternSource = PatternSource.flash,
                 flash_images: Sequence[int] = (0,), bit_depth: int = 8, leds: Leds = Leds.white,
                 trigger_out1: TriggerOutput | None = None, trigger_out2: TriggerOutput | None = None,
                 video_output=None, trigger_in: Callable[[], None] | None = None, serial: str | None = None,
                 timeout_s: float = 2.0, validation_timeout_s: float = 5.0, auto_recover: bool = True,
                 max_resets: int = 2, sleep: Callable[[float], None] = time.sleep):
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
        if isinstance(max_resets, bool) or not isinstance(max_resets, int) or max_resets < 1:
            raise ValueError(f"max_resets: expected an integer >= 1, got {max_resets!r}")
        self.max_resets = max_resets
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

    def responding(self) -> bool:
        """Whether the controller answers a status query and, when started, runs its sequence.

        One USB round trip (at most ``timeout_s``); False for a projector that is not connected.
        """
        if not self.is_connected:
            return False
        try:
            running = self.controller.main_status().sequencer_running
        except (DeviceTimeout, DeviceDisconnected, DLPC350ProtocolError):
            return False
        return running or not self._running

    def recover(self, resume: bool = True) -> None:
        """Reset the projector's USB port, reconnect and reload the configuration.

        For the known LightCrafter 4500 fault where the controller stops
        answering USB commands (and showing patterns) until its port is reset.
        Tries up to ``max_resets`` resets; a sequence that was running is
        started again when ``resume`` (the capture loop passes False: it arms
        the camera first).

        Raises
        ------
        ProjectorLost
            It did not come back: not on the bus after the reset, or still not answering.
        """
        was_running = self._running
        self._running = False
        self.recoveries += 1
        last: DeviceError | None = None
        resets = 0
        while resets < self.max_resets:
            resets += 1
            try:
                self._reset_and_reload()
            except (DevicePermissionError, MissingBackend) as exc:  # no use trying again
                last = exc
                break
            except DeviceError as exc:  # not back on the bus, still silent, a failed reset
                last = exc
                continue
            last = None
            break
        if last is not None:
            self._connected = False
            self.controller.close()
            raise ProjectorLost(f"{self.description}: stopped answering and did not come back after {resets} USB "
                                f"port reset{'s' if resets > 1 else ''} ({last}). Power-cycle the projector (its "
                                "power supply, not only the USB cable), check that `rig devices` lists it, then "
                                "start again") from last
        if was_running and resume:
            self._start()
            self._running = True

    def _reset_and_reload(self) -> None:
        self._connected = False
        self.controller.transport.reset()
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

    def _with_recovery(self, action: Callable[[], None]) -> None:
        try:
            action()
        except DeviceTimeout:
            if not self.auto_recover:
                raise
            self.recover(resume=False)  # the action itself starts, stops or reloads what it needs
            action()
