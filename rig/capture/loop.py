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

import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from rig.capture.assembler import AssemblerMode, CaptureStats, PhaseSet, SetAssembler
from rig.devices import Camera, CameraSettings, DeviceError, Frame, PatternSequence, Projector, TriggerMode
from rig.patterns import PatternSpec, fringe_patterns

__all__ = ["CaptureLoop", "CaptureStep"]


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

    Raises
    ------
    ValueError
        Patterns that don't match the specification or the projector, or trigger modes that
        can't synchronize the two devices.
    """

    def __init__(self, projector: Projector, camera: Camera, patterns: np.ndarray | None = None,
                 sequence: PatternSequence | None = None, camera_settings: CameraSettings | None = None,
                 spec: PatternSpec | None = None, mode: AssemblerMode | str = AssemblerMode.set, *,
                 window: int | None = None, max_pending: int = 4, read_timeout_s: float = 1.0):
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
        self._opened: list = []
        self._running = False
        self._stop_requested = threading.Event()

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
        self._stop_requested.clear()
        self._running = True

    def stop(self) -> None:
        """Stop the projector, then the camera; close the devices :meth:`start` connected."""
        if not self._running:
            return
        self._running = False
        try:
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

        Raises
        ------
        DeviceError
            The loop isn't started; DeviceTimeout when no frame came within the timeout.
        """
        if not self._running:
            raise DeviceError("capture loop: read() needs a started loop, call start() first")
        timeout_s = self.read_timeout_s if timeout_s is None else float(timeout_s)
        if self.sequence.trigger_mode is TriggerMode.software:
            self.projector.trigger()
        if self.camera_settings.trigger_mode is TriggerMode.software:
            self.camera.trigger()
        frame = self.camera.read(timeout_s)
        host_time = time.time()
        return CaptureStep(frame=frame, host_time=host_time, sets=tuple(self.assembler.push(frame)))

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
