"""The simulated projector and camera, wired like the real rig.

:class:`SimulatedRig` holds the world both devices share: the scene, the
calibration, the renderer and the clock. Its :class:`SimProjector` shows a
pattern sequence on its own timer (or on software triggers) and sends a
trigger pulse at the start of each pattern; its :class:`SimCamera`, in
external trigger mode, starts an exposure at each pulse. A frame is
rendered when it is read, at the time it was exposed: the scene at
mid-exposure, lit by whatever the projector showed during the exposure
(weighted by how long it showed it), plus the room light, with the sensor's
noise drawn from the rig's random generator.

With a :class:`~rig.sim.clock.SimulatedClock` (the default), reading a frame
that isn't exposed yet moves the clock forward to the end of its exposure,
so tests run fast and give the same timestamps on every run.

Examples
--------
>>> from rig.sim.scenes import plane_scene
>>> rig = SimulatedRig(plane_scene(), rng=0)
>>> s = rig.capture_set()
>>> s.images.shape, s.trigger_indices.tolist(), s.pattern_indices.tolist()
((3, 480, 640), [0, 1, 2], [0, 1, 2])
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from rig.calibration import Calibration
from rig.devices import (
    CameraBase,
    CameraSettings,
    ContextDevice,
    DeviceError,
    DeviceTimeout,
    Frame,
    PatternSequence,
    TriggerMode,
)
from rig.patterns import PatternSpec, fringe_patterns
from rig.sim.calibration import simulated_calibration
from rig.sim.clock import Clock, SimulatedClock
from rig.sim.render import GroundTruth, PixelGeometry, Renderer, RenderSettings
from rig.sim.scenes import Scene

__all__ = ["SimulatedRig", "SimProjector", "SimCamera", "FrameTruth", "CapturedSet"]


@dataclass(frozen=True)
class FrameTruth:
    """The truth behind one simulated frame.

    Attributes
    ----------
    geometry : PixelGeometry of the scene at mid-exposure.
    image : (H, W) float32, DN, the noiseless image (before noise, rounding, clipping).
    noise_std : (H, W) float32, DN, read + shot + quantization noise std of each pixel.
    time : float, s, mid-exposure.
    """

    geometry: PixelGeometry
    image: np.ndarray
    noise_std: np.ndarray
    time: float


@dataclass(frozen=True)
class CapturedSet:
    """One phase-shift set captured by the simulated rig.

    Attributes
    ----------
    images : (N, H, W) uint8, in projection order.
    trigger_indices : (N,) int64, the frames' trigger indices.
    timestamps : (N,) float64, s, exposure starts.
    pattern_indices : (N,) int64, pattern shown for each frame.
    truth : GroundTruth (its ``times`` are the mid-exposure times).
    """

    images: np.ndarray
    trigger_indices: np.ndarray
    timestamps: np.ndarray
    pattern_indices: np.ndarray
    truth: GroundTruth


@dataclass
class _Run:
    """One start..stop of the projector."""

    t_start: float
    sequence: PatternSequence
    emitted: np.ndarray  # (N, Hp, Wp) float32
    t_stop: float = math.inf
    pulses: list = field(default_factory=list)  # software mode: pulse times

    @property
    def n_patterns(self) -> int:
        return len(self.emitted)

    def pulse_time(self, n: int) -> float | None:
        """Time of the n-th pulse of this run (None if there is none, or not yet in software mode)."""
        if self.sequence.trigger_mode is TriggerMode.software:
            return self.pulses[n] if n < len(self.pulses) else None
        if not self.sequence.repeat and n >= self.n_patterns:
            return None
        t = self.t_start + n * self.sequence.period_us * 1e-6
        return t if t < self.t_stop else None

    def first_pulse_at_or_after(self, t: float) -> int:
        """Index of the first pulse at time >= t (it may not exist)."""
        if self.sequence.trigger_mode is TriggerMode.software:
            return int(np.searchsorted(np.asarray(self.pulses, dtype=np.float64), t, side="left"))
        period = self.sequence.period_us * 1e-6
        return max(0, int(math.ceil((t - self.t_start) / period - 1e-9)))

    def pulse_count(self) -> float:
        """Number of pulses of this run (so far, in software mode; math.inf while an internal timer repeats)."""
        if self.sequence.trigger_mode is TriggerMode.software:
            return len(self.pulses)
        period = self.sequence.period_us * 1e-6
        n = math.inf if self.sequence.repeat else self.n_patterns
        if self.t_stop < math.inf:
            n = min(n, max(0, int(math.ceil((self.t_stop - self.t_start) / period - 1e-9))))
        return n

    def display(self, n: int) -> tuple[float, float]:
        """[start, end) of the n-th pattern's display."""
        t0 = self.pulse_time(n)
        end = t0 + self.sequence.exposure_us * 1e-6
        nxt = self.pulse_time(n + 1)
        if nxt is not None:
            end = min(end, nxt)
        return t0, min(end, self.t_stop)


class SimProjector(ContextDevice):
    """The simulated DLPC350: shows a pattern sequence and sends a trigger pulse per pattern.

    Made by :class:`SimulatedRig`; implements :class:`rig.devices.Projector`.
    """

    def __init__(self, rig: "SimulatedRig"):
        self._rig = rig
        self._connected = False
        self._patterns = None
        self._emitted = None
        self._sequence = None
        self._runs: list[_Run] = []

    @property
    def size(self) -> tuple[int, int]:
        return self._rig.calibration.projector_size

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_running(self) -> bool:
        return bool(self._runs) and self._runs[-1].t_stop > self._rig.clock.now()

    @property
    def patterns(self) -> np.ndarray | None:
        """(N, height, width) uint8, the loaded sequence (read-only), or None."""
        return self._patterns

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        if self._connected and self.is_running:
            self.stop()
        self._connected = False

    def _require(self, what: str) -> None:
        if not self._connected:
            raise DeviceError(f"projector: {what} needs a connected projector, call connect() first")

    def configure(self, patterns: np.ndarray, sequence: PatternSequence | None = None) -> None:
        """Load the pattern sequence.

        Parameters
        ----------
        patterns : (N, height, width) uint8, projection order (N >= 1).
        sequence : PatternSequence (default: 8333 µs exposure and period, internal timer, repeating).
        """
        self._require("configure()")
        if self.is_running:
            raise DeviceError("projector: configure() while running, call stop() first")
        if sequence is None:
            sequence = PatternSequence()
        if not isinstance(sequence, PatternSequence):
            raise TypeError(f"sequence: expected a PatternSequence, got {type(sequence).__name__}")
        p = np.asarray(patterns)
        w, h = self.size
        if p.ndim == 2:
            p = p[None]
        if p.ndim != 3 or p.shape[1:] != (h, w) or p.dtype != np.uint8 or len(p) < 1:
            raise ValueError(f"patterns: expected (N, {h}, {w}) uint8 with N >= 1, got {p.shape} {p.dtype}")
        p = p.copy()
        p.setflags(write=False)
        self._patterns = p
        self._emitted = self._rig.renderer.emitted(p)
        self._sequence = sequence

    def start(self) -> None:
        self._require("start()")
        if self._sequence is None:
            raise DeviceError("projector: start() before configure()")
        if self.is_running:
            raise DeviceError("projector: start() while already running")
        self._runs.append(_Run(self._rig.clock.now(), self._sequence, self._emitted))
        if len(self._runs) > 8:
            del self._runs[0]

    def stop(self) -> None:
        self._require("stop()")
        if self.is_running:
            self._runs[-1].t_stop = self._rig.clock.now()

    def trigger(self) -> None:
        """Show the next pattern now (software trigger mode) and send a trigger pulse."""
        self._require("trigger()")
        if not self.is_running:
            raise DeviceError("projector: trigger() needs a started projector")
        run = self._runs[-1]
        if run.sequence.trigger_mode is not TriggerMode.software:
            raise DeviceError(f"projector: trigger() in {run.sequence.trigger_mode.value} mode, "
                              "configure trigger_mode=software")
        if not run.sequence.repeat and len(run.pulses) >= run.n_patterns:
            raise DeviceError("projector: the sequence was shown once (repeat=False) and has ended")
        run.pulses.append(self._rig.clock.now())

    # ---- what the rest of the simulated rig asks

    def _pulse(self, t_from: float, k: int):
        """The k-th pulse (0-based) at or after ``t_from``: (time, run, n), or None if it isn't (yet) there.

        Pulses still to come in a running internal-timer sequence are known in advance.
        """
        for run in self._runs:
            if run.t_stop <= t_from:
                continue
            n0 = run.first_pulse_at_or_after(t_from)
            available = run.pulse_count() - n0
            if k < available:
                return run.pulse_time(n0 + k), run, n0 + k
            k -= max(available, 0)
        return None

    def _shown(self, t0: float, t1: float):
        """Patterns shown during [t0, t1): list of (emitted image (Hp, Wp), seconds shown, pattern index)."""
        out = []
        for run in self._runs:
            if run.t_stop <= t0:
                continue
            n = max(0, run.first_pulse_at_or_after(t0) - 1)
            while True:
                tp = run.pulse_time(n)
                if tp is None or tp >= t1:
                    break
                a, b = run.display(n)
                overlap = min(b, t1) - max(a, t0)
                if overlap > 0:
                    k = n % run.n_patterns
                    out.append((run.emitted[k], overlap, k))
                n += 1
        return out

    def _pattern_at(self, t: float) -> int:
        """Index of the pattern shown at time ``t``, -1 if the projector is dark."""
        for run in reversed(self._runs):
            if not run.t_start <= t < run.t_stop:
                continue
            n = run.first_pulse_at_or_after(t)
            for m in (n, n - 1):
                if 0 <= m < run.pulse_count():
                    a, b = run.display(m)
                    if a <= t < b:
                        return m % run.n_patterns
        return -1


class SimCamera(CameraBase):
    """The simulated camera; implements :class:`rig.devices.Camera`.

    Its trigger input is wired to the projector's trigger output. An exposure
    can't start while the previous one and its readout (``readout_us``) are
    still running: such a trigger is dropped (its index is skipped). The
    state checks (and their messages) are :class:`rig.devices.CameraBase`'s,
    as for the hardware cameras.
    """

    def __init__(self, rig: "SimulatedRig", readout_us: float = 200.0, keep_truth: int = 64):
        self._rig = rig
        self._connected = False
        self._settings: CameraSettings | None = None
        self._running = False
        self._t_start = 0.0
        self._t_stop = math.inf
        self._next_index = 0
        self._busy_until = -math.inf
        self._software_triggers: list[float] = []
        self.readout_us = float(readout_us)
        self._keep = int(keep_truth)
        self._truth: OrderedDict[int, FrameTruth] = OrderedDict()

    @property
    def size(self) -> tuple[int, int]:
        return self._rig.calibration.camera_size

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_acquiring(self) -> bool:
        return self._running

    @property
    def settings(self) -> CameraSettings | None:
        return self._settings

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        if self._running:
            self.stop()
        self._connected = False

    def configure(self, settings: CameraSettings | None = None) -> None:
        self._settings = self._checked_settings(settings)

    def start(self) -> None:
        self._check_start()
        self._running = True
        self._t_start = self._rig.clock.now()
        self._t_stop = math.inf
        self._next_index = 0
        self._busy_until = -math.inf
        self._software_triggers = []
        self._truth.clear()

    def stop(self) -> None:
        self._require("stop()")
        if self._running:
            self._running = False
            self._t_stop = self._rig.clock.now()

    def trigger(self) -> None:
        """Start an exposure now (software trigger mode)."""
        self._check_trigger()
        self._software_triggers.append(self._rig.clock.now())

    def truth(self, trigger_index: int) -> FrameTruth:
        """The truth of a recent frame (the last ``keep_truth`` frames are kept)."""
        try:
            return self._truth[int(trigger_index)]
        except KeyError:
            raise KeyError(f"trigger_index: no truth kept for frame {trigger_index}; "
                           f"kept: {list(self._truth)[:1]}..{list(self._truth)[-1:]}") from None

    def _trigger_time(self, k: int):
        """Time of the k-th trigger since start, or None if it hasn't come (yet)."""
        mode = self._settings.trigger_mode
        if mode is TriggerMode.internal:
            t = self._t_start + k * self._settings.frame_period_us * 1e-6
        elif mode is TriggerMode.software:
            t = self._software_triggers[k] if k < len(self._software_triggers) else None
        else:
            hit = self._rig.projector._pulse(self._t_start, k)
            t = None if hit is None else hit[0]
        if t is None or t >= self._t_stop:
            return None
        return t

    def read(self, timeout_s: float = 1.0) -> Frame:
        """The next frame, exposing and rendering it; waits (on the rig's clock) up to ``timeout_s``.

        After :meth:`stop` the frames exposed before it can still be read.
        """
        timeout_s = self._checked_timeout(timeout_s, acquiring=self._running or self._t_stop != math.inf)
        clock = self._rig.clock
        deadline = clock.now() + timeout_s
        exposure_s = self._settings.exposure_us * 1e-6
        while True:
            t = self._trigger_time(self._next_index)
            if t is None:
                # nothing scheduled: on a simulated clock nothing can arrive while we wait
                if clock.is_simulated:
                    clock.sleep(timeout_s)
                    raise DeviceTimeout(f"camera: no trigger within {timeout_s} s "
                                        f"(trigger mode {self._settings.trigger_mode.value})")
                if clock.now() >= deadline:
                    raise DeviceTimeout(f"camera: no trigger within {timeout_s} s")
                clock.sleep(min(1e-3, max(0.0, deadline - clock.now())))
                continue
            if t < self._busy_until:  # the previous exposure or its readout is still running: dropped
                self._next_index += 1
                continue
            ready = t + exposure_s + self.readout_us * 1e-6
            if ready > deadline:
                clock.sleep(max(0.0, deadline - clock.now()))
                raise DeviceTimeout(f"camera: the next frame (exposure at {t:.6f} s) isn't ready within "
                                    f"{timeout_s} s")
            if clock.now() < ready:
                clock.sleep(ready - clock.now())
            index = self._next_index
            self._next_index += 1
            self._busy_until = ready
            return self._expose(index, t, exposure_s)

    def _expose(self, index: int, t: float, exposure_s: float) -> Frame:
        rig = self._rig
        s = self._settings
        mid = t + exposure_s / 2
        geometry = rig.renderer.geometry(rig.scene.mesh_at(mid))
        shown = rig.projector._shown(t, t + exposure_s)
        if shown:
            emitted = np.stack([e for e, _, _ in shown])
            weights = np.array([d / exposure_s for _, d, _ in shown])
        else:
            w, h = rig.calibration.projector_size
            emitted, weights = np.zeros((0, h, w), np.float32), np.zeros(0)
        image = rig.renderer.exposure_image(geometry, emitted, weights, s.exposure_us, s.gain)
        captured = rig.renderer.expose(image, rig.rng, s.gain)
        captured.setflags(write=False)
        if self._keep > 0:
            self._truth[index] = FrameTruth(geometry=geometry, image=image,
                                            noise_std=rig.renderer.noise_std(image, s.gain), time=mid)
            while len(self._truth) > self._keep:
                self._truth.popitem(last=False)
        return Frame(image=captured, trigger_index=index, timestamp=t, exposure_us=float(s.exposure_us),
                     pattern_index=rig.projector._pattern_at(t))


class SimulatedRig:
    """A simulated projector and camera looking at a scene, on one clock.

    Parameters
    ----------
    scene : Scene (``mesh_at(t)``, camera frame, mm); can be replaced later (``rig.scene = ...``).
    calibration : Calibration (default :func:`rig.sim.calibration.simulated_calibration`).
    settings : RenderSettings (projector light, room light, sensor noise).
    clock : Clock (default a new SimulatedClock at t = 0).
    rng : seed or Generator for the sensor noise.
    camera_readout_us : dead time after each exposure, µs.

    Attributes
    ----------
    projector : SimProjector
    camera : SimCamera (trigger input wired to the projector's trigger output)
    renderer : Renderer
    """

    def __init__(self, scene: Scene, calibration: Calibration | None = None,
                 settings: RenderSettings | None = None, clock: Clock | None = None, rng=None,
                 camera_readout_us: float = 200.0):
        if not hasattr(scene, "mesh_at"):
            raise TypeError(f"scene: expected a Scene (with mesh_at(t)), got {type(scene).__name__}")
        self.scene = scene
        self.calibration = simulated_calibration() if calibration is None else calibration
        self.renderer = Renderer(self.calibration, settings)
        self.clock = SimulatedClock() if clock is None else clock
        self.rng = np.random.default_rng(rng)
        self.projector = SimProjector(self)
        self.camera = SimCamera(self, readout_us=camera_readout_us)

    def capture_set(self, patterns: np.ndarray | None = None, spec: PatternSpec | None = None,
                    sequence: PatternSequence | None = None, camera_settings: CameraSettings | None = None,
                    timeout_s: float = 1.0) -> CapturedSet:
        """Project one phase-shift set once and capture it, through the device interface.

        Parameters
        ----------
        patterns : (N, Hp, Wp) uint8; default ``fringe_patterns(spec)``.
        spec : PatternSpec for the default patterns (default ``PatternSpec()``).
        sequence : PatternSequence (default 8333 µs exposure and period); shown once.
        camera_settings : CameraSettings (default 8000 µs exposure, gain 1); the trigger is external.
        timeout_s : per-frame read timeout (rig clock).

        Returns
        -------
        CapturedSet with the images, their trigger indices and timestamps, and the ground truth
        (geometry of the middle exposure).
        """
        if patterns is None:
            patterns = fringe_patterns(PatternSpec() if spec is None else spec)
        patterns = np.asarray(patterns)
        seq = (sequence or PatternSequence()).model_copy(update={"repeat": False,
                                                                "trigger_mode": TriggerMode.internal})
        cam = (camera_settings or CameraSettings()).model_copy(update={"trigger_mode": TriggerMode.external})
        opened = []
        for dev in (self.projector, self.camera):
            if not dev.is_connected:
                dev.connect()
                opened.append(dev)
        try:
            if self.projector.is_running:
                self.projector.stop()
            if self.camera.is_acquiring:
                self.camera.stop()
            self.projector.configure(patterns, seq)
            self.camera.configure(cam)
            self.camera.start()
            self.projector.start()
            frames = [self.camera.read(timeout_s) for _ in range(len(patterns))]
            self.projector.stop()
            self.camera.stop()
            truths = [self.camera.truth(f.trigger_index) for f in frames]
        finally:
            for dev in opened:
                dev.close()
        ref = len(frames) // 2
        g = truths[ref].geometry
        truth = GroundTruth(
            xyz=g.xyz.astype(np.float32), projector_uv=g.projector_uv.astype(np.float32), seen=g.seen.copy(),
            lit=g.lit.copy(), images=np.stack([tr.image for tr in truths]),
            noise_std=np.stack([tr.noise_std for tr in truths]),
            times=np.array([tr.time for tr in truths]), reference_index=ref,
            static=all(tr.geometry is g for tr in truths))
        return CapturedSet(
            images=np.stack([f.image for f in frames]),
            trigger_indices=np.array([f.trigger_index for f in frames], dtype=np.int64),
            timestamps=np.array([f.timestamp for f in frames]),
            pattern_indices=np.array([f.pattern_index for f in frames], dtype=np.int64),
            truth=truth)
