"""The capture loop: drive the projector and camera, hand out frames and phase-shift sets.

:class:`CaptureLoop` works with any :class:`rig.devices.Projector` and
:class:`rig.devices.Camera` (the simulated rig, the DLPC350, GenICam/Basler/UVC
cameras). It configures the projector's pattern sequence and the camera's
trigger, arms the camera before the projector starts (so the camera's trigger
index 0 is the first pattern of the cycle), and stops them in the reverse
order. Every frame read is stamped with the host's time of arrival and goes
through a :class:`~rig.capture.assembler.SetAssembler`, which groups frames
into sets by trigger index and counts drops, duplicates and reordering.

Synchronization, from the sequence's and the camera's trigger modes:

- projector ``internal`` + camera ``external``: the projector's timer drives
  the camera through the trigger cable (the rig's normal mode);
- projector ``software`` + camera ``external``: each read triggers the
  projector, whose trigger output starts the exposure;
- projector ``software`` + camera ``software``: each read shows the next
  pattern, then triggers the camera (a projector driven as a display and a
  camera without trigger input).

A projector that stops answering (the LightCrafter 4500's known fault on long
sessions) is brought back when it can be (a
:class:`rig.devices.RecoverableProjector`): a read that misses its trigger
asks the projector whether it still answers (with a software-triggered camera,
which can't miss a trigger, the projector is also asked every
``projector_check_s``). If not, the loop stops the camera, has the projector
reset, reconnected and reloaded, arms the camera again and restarts the
sequence, and goes on reading. The trigger indices it hands out then go on
from the next phase-shift set after the outage, past the triggers missed
(with the projector on its own timer, every pattern period the outage
lasted): the frames lost are gaps in the indices, counted by the assembler as
dropped and listed in :attr:`CaptureLoop.outages`, never silently missing. A
projector that does not come back ends the capture with
:class:`rig.devices.ProjectorLost`, which says what to do.

Examples
--------
>>> from rig.sim.devices import SimulatedRig
>>> from rig.sim.scenes import plane_scene
>>> rig = SimulatedRig(plane_scene(), rng=0)
>>> with CaptureLoop(rig.projector, rig.camera) as loop:     # doctest: +SKIP
...     phase_set = next(loop.sets())
>>> phase_set.trigger_indices.tolist()                        # doctest: +SKIP
[0, 1, 2]
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from rig.capture.assembler import AssemblerMode, CaptureStats, PhaseSet, SetAssembler
from rig.devices import (
    Camera,
    CameraSettings,
    DeviceError,
    DeviceTimeout,
    Frame,
    PatternSequence,
    Projector,
    ProjectorLost,
    RecoverableProjector,
    TriggerMode,
)
from rig.patterns import PatternSpec, fringe_patterns

__all__ = ["CaptureLoop", "CaptureStep", "Outage"]


@dataclass(frozen=True)
class Outage:
    """One time the projector stopped answering during a capture and was brought back.

    Attributes
    ----------
    after_index : int, the last trigger index received before it (-1: none yet).
    lost_frames : int, trigger indices skipped: the triggers missed and the rest of their
        phase-shift set (the restarted sequence begins a new set at ``after_index + lost_frames + 1``).
    seconds : float, s, host time from noticing it to resuming.
    cause : str, how it was noticed (a missed trigger, a status query unanswered).
    """

    after_index: int
    lost_frames: int
    seconds: float
    cause: str


@dataclass(frozen=True)
class CaptureStep:
    """One camera frame and what it completed.

    Attributes
    ----------
    frame : Frame, as the camera delivered it.
    host_time : float, s, ``time.time()`` when it arrived.
    sets : tuple of PhaseSet completed by this frame (often empty in "set" mode).
    """

    frame: Frame
    host_time: float
    sets: tuple[PhaseSet, ...]


class CaptureLoop:
    """Capture phase-shift sets from a projector and a triggered camera.

    Parameters
    ----------
    projector : Projector (connected or not; one not connected is connected by
        :meth:`start` and closed by :meth:`stop`).
    camera : Camera (same).
    patterns : (N, Hp, Wp) uint8, the projector images in projection order
        (default ``fringe_patterns(spec)``).
    sequence : PatternSequence (default: 8333 µs exposure and period, internal timer, repeating).
    camera_settings : CameraSettings (default: 8000 µs, external trigger).
    spec : PatternSpec of the patterns (default ``PatternSpec()``); gives the phase shifts.
    mode : AssemblerMode or its name, "set" or "sliding" (see :class:`SetAssembler`).
    window : frames per set in "sliding" mode (default N).
    max_pending : reordering tolerance of the assembler, frames.
    read_timeout_s : default timeout of each camera read, s (device clock).
    recover_projector : bring back a projector that stopped answering (see the module docstring);
        False: a missed trigger ends the capture.
    projector_check_s : host seconds between status queries of the projector while capturing; None
        (default): every 1 s with a software-triggered camera (it can't miss the projector's trigger),
        otherwise only when a trigger is missed; 0: never.

    Attributes
    ----------
    outages : list of :class:`Outage`, of the current (or last) run.

    Raises
    ------
    ValueError
        Patterns that don't match the specification or the projector, or trigger modes that
        can't synchronize the two devices.
    """

    def __init__(self, projector: Projector, camera: Camera, patterns: np.ndarray | None = None,
                 sequence: PatternSequence | None = None, camera_settings: CameraSettings | None = None,
                 spec: PatternSpec | None = None, mode: AssemblerMode | str = AssemblerMode.set, *,
                 window: int | None = None, max_pending: int = 4, read_timeout_s: float = 1.0,
                 recover_projector: bool = True, projector_check_s: float | None = None):
        for name, dev, proto in (("projector", projector, Projector), ("camera", camera, Camera)):
            if not isinstance(dev, proto):
                raise TypeError(f"{name}: expected a rig.devices.{proto.__name__}, got {type(dev).__name__}")
        spec = PatternSpec() if spec is None else spec
        if not isinstance(spec, PatternSpec):
            raise TypeError(f"spec: expected a PatternSpec, got {type(spec).__name__}")
        patterns = fringe_patterns(spec) if patterns is None else np.asarray(patterns)
        if patterns.ndim != 3 or patterns.dtype != np.uint8 or len(patterns) != spec.n_patterns:
            raise ValueError(f"patterns: expected ({spec.n_patterns}, H, W) uint8, one per phase shift of spec, "
                             f"got {patterns.shape} {patterns.dtype}")
        sequence = PatternSequence() if sequence is None else sequence
        camera_settings = CameraSettings() if camera_settings is None else camera_settings
        if not isinstance(sequence, PatternSequence):
            raise TypeError(f"sequence: expected a PatternSequence, got {type(sequence).__name__}")
        if not isinstance(camera_settings, CameraSettings):
            raise TypeError(f"camera_settings: expected CameraSettings, got {type(camera_settings).__name__}")
        pm, cm = sequence.trigger_mode, camera_settings.trigger_mode
        if pm is TriggerMode.internal and cm is not TriggerMode.external:
            raise ValueError("camera_settings.trigger_mode: with the projector on its own timer the camera must "
                             f"take the projector's trigger (external), got {cm.value}")
        if pm is TriggerMode.software and cm is TriggerMode.internal:
            raise ValueError("camera_settings.trigger_mode: a free-running camera isn't synchronized with a "
                             "software-triggered projector; expected external or software, got internal")
        if not sequence.repeat:
            raise ValueError("sequence.repeat: a capture loop runs the sequence in a loop, expected True, got False")
        if not (read_timeout_s > 0):
            raise ValueError(f"read_timeout_s: expected a positive timeout, got {read_timeout_s}")
        if projector_check_s is None:
            projector_check_s = 1.0 if cm is TriggerMode.software else 0.0
        if not (projector_check_s >= 0 and math.isfinite(projector_check_s)):
            raise ValueError(f"projector_check_s: expected a time >= 0 (s) or None, got {projector_check_s}")
        self.projector = projector
        self.camera = camera
        self.patterns = patterns.copy()
        self.patterns.setflags(write=False)
        self.sequence = sequence
        self.camera_settings = camera_settings
        self.spec = spec
        self.read_timeout_s = float(read_timeout_s)
        self._assembler_args = dict(n_patterns=spec.n_patterns, shifts=spec.shifts, mode=mode, window=window,
                                    max_pending=max_pending, first_index=0)
        self.assembler = SetAssembler(**self._assembler_args)  # validates mode and window now
        self.mode = self.assembler.mode
        self.recover_projector = bool(recover_projector)
        self.projector_check_s = float(projector_check_s)
        self.outages: list[Outage] = []
        self._opened: list = []
        self._running = False
        self._stop_requested = threading.Event()
        self._reset_counting()

    def _reset_counting(self) -> None:
        self._offset = 0  # trigger index of the camera's frame 0 since its last start
        self._last_index = -1
        self._last_arrival = time.monotonic()
        self._next_check = time.monotonic() + self.projector_check_s
        self._projector_lost = False

    # -- life cycle

    @property
    def is_running(self) -> bool:
        return self._running

    @property
    def stats(self) -> CaptureStats:
        """Counters of the current (or last) run."""
        return self.assembler.stats

    def start(self) -> None:
        """Configure both devices, arm the camera, start the projector."""
        if self._running:
            raise DeviceError("capture loop: start() while running, call stop() first")
        self._opened = []
        try:
            for dev in (self.projector, self.camera):
                if not dev.is_connected:
                    dev.connect()
                    self._opened.append(dev)
            self.projector.configure(self.patterns, self.sequence)
            self.camera.configure(self.camera_settings)
            self.camera.start()
            try:
                self.projector.start()
            except BaseException:
                self.camera.stop()
                raise
        except BaseException:
            self._close_opened()
            raise
        self.assembler = SetAssembler(**self._assembler_args)
        self.outages = []
        self._reset_counting()
        self._stop_requested.clear()
        self._running = True

    @property
    def outage_frames(self) -> int:
        """Frames lost to projector outages in the current (or last) run (gaps in the trigger indices)."""
        return sum(o.lost_frames for o in self.outages)

    def stop(self) -> None:
        """Stop the projector, then the camera; close the devices :meth:`start` connected."""
        if not self._running:
            return
        self._running = False
        try:
            if not self._projector_lost:  # a projector that didn't come back is closed already
                self.projector.stop()
        finally:
            try:
                self.camera.stop()
            finally:
                self._close_opened()

    def request_stop(self) -> None:
        """Ask :meth:`run` (in another thread) to return after the frame it is reading."""
        self._stop_requested.set()

    def _close_opened(self) -> None:
        for dev in reversed(self._opened):
            dev.close()
        self._opened = []

    def __enter__(self) -> "CaptureLoop":
        self.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.stop()

    # -- reading

    def read(self, timeout_s: float | None = None) -> CaptureStep:
        """Read the next camera frame and feed it to the assembler.

        A missed trigger of a projector that stopped answering is recovered from here (see the
        module docstring); the frame returned is then the first one after the outage.

        Raises
        ------
        DeviceError
            The loop isn't started; DeviceTimeout when no frame came within the timeout (and the
            projector answers: the camera's problem); ProjectorLost when the projector stopped
            answering and did not come back.
        """
        if not self._running:
            raise DeviceError("capture loop: read() needs a started loop, call start() first")
        timeout_s = self.read_timeout_s if timeout_s is None else float(timeout_s)
        if self.projector_check_s > 0 and time.monotonic() >= self._next_check:
            self._next_check = time.monotonic() + self.projector_check_s
            if self._projector_stalled():
                self._recover("the projector did not answer a status query", missed=0)
        try:
            frame = self._next_frame(timeout_s)
        except DeviceTimeout as exc:
            if not self._projector_stalled():
                raise
            self._recover(f"a missed trigger ({exc})", missed=1)
            frame = self._next_frame(timeout_s)
        host_time = time.time()
        return CaptureStep(frame=frame, host_time=host_time, sets=tuple(self.assembler.push(frame)))

    def _next_frame(self, timeout_s: float) -> Frame:
        if self.sequence.trigger_mode is TriggerMode.software:
            self.projector.trigger()
        if self.camera_settings.trigger_mode is TriggerMode.software:
            self.camera.trigger()
        frame = self.camera.read(timeout_s)
        if self._offset:
            frame = dataclasses.replace(frame, trigger_index=frame.trigger_index + self._offset)
        self._last_index = max(self._last_index, frame.trigger_index)
        self._last_arrival = time.monotonic()
        return frame

    def _projector_stalled(self) -> bool:
        """Whether the projector stopped answering (False for one that can't tell, or with recovery off)."""
        return (self.recover_projector and isinstance(self.projector, RecoverableProjector)
                and not self.projector.responding())

    def _recover(self, cause: str, missed: int) -> None:
        """Bring the projector back and go on from the next set after the triggers missed."""
        t0 = time.monotonic()
        self.camera.stop()
        try:
            self.projector.recover(resume=False)
        except ProjectorLost as exc:
            self._projector_lost = True
            raise ProjectorLost(f"capture loop: {cause} after trigger index {self._last_index}: {exc}") from exc
        if self.sequence.trigger_mode is TriggerMode.internal:  # its timer would have gone on all along
            missed = max(missed, round((time.monotonic() - self._last_arrival) / (self.sequence.period_us * 1e-6)))
        self.camera.start()  # armed before the projector starts: its frame 0 is the first pattern again
        self.projector.start()
        n = self.spec.n_patterns
        first = self._last_index + 1 + missed
        self._offset = -(-first // n) * n
        self.outages.append(Outage(after_index=self._last_index, lost_frames=self._offset - self._last_index - 1,
                                   seconds=time.monotonic() - t0, cause=cause))

    def read_frame(self, timeout_s: float | None = None) -> Frame:
        """:meth:`read`'s frame (its sets are counted in :attr:`stats`; use :meth:`read` to get them)."""
        return self.read(timeout_s).frame

    def steps(self, n_frames: int | None = None, stop: threading.Event | None = None) -> Iterator[CaptureStep]:
        """:meth:`read` ``n_frames`` times (forever with None), until :meth:`request_stop` or ``stop`` is set."""
        k = 0
        while (n_frames is None or k < n_frames) and not self._stop_requested.is_set() \
                and not (stop is not None and stop.is_set()):
            yield self.read()
            k += 1

    def frames(self, n_frames: int | None = None, stop: threading.Event | None = None) -> Iterator[Frame]:
        """The camera frames, in the order they arrive (as :meth:`steps`)."""
        for step in self.steps(n_frames, stop):
            yield step.frame

    def sets(self, n_sets: int | None = None) -> Iterator[PhaseSet]:
        """The phase-shift sets, in increasing index, until ``n_sets`` came (forever with None)."""
        k = 0
        for step in self.steps():
            for s in step.sets:
                if n_sets is not None and k >= n_sets:
                    return
                yield s
                k += 1
            if n_sets is not None and k >= n_sets:
                return

    def run(self, on_step: Callable[[CaptureStep], None], n_frames: int | None = None) -> CaptureStats:
        """Start (if needed), call ``on_step`` for each frame until ``n_frames`` or :meth:`request_stop`, stop.

        Meant to run in a thread of its own; ``on_step`` should not block for long (the camera's
        buffer fills while it does).
        """
        started_here = not self._running
        if started_here:
            self.start()
        try:
            for step in self.steps(n_frames):
                on_step(step)
        finally:
            if started_here:
                self.stop()
        return self.stats

    def settings(self) -> dict:
        """The rig's settings as JSON-ready data (for :class:`rig.record.Recorder`)."""
        return {
            "projector": type(self.projector).__name__,
            "camera": type(self.camera).__name__,
            "sequence": self.sequence.model_dump(mode="json"),
            "camera_settings": self.camera_settings.model_dump(mode="json"),
            "mode": self.mode.value,
            "window": self.assembler.window,
            "n_patterns": self.spec.n_patterns,
        }
