"""The decoder process: frames in (live rig or a recording), scans out on the lossless channel.

One OS process (started by :class:`rig.pipeline.Pipeline` with the ``spawn``
method) runs:

* a **capture thread**: reads camera frames (the simulated rig through its
  device interface, the devices of a rig configuration (:mod:`rig.pipeline.hardware`),
  or a recording's frames), writes each one to the
  :class:`Recorder` first (live sessions with a recording path), then puts
  it on the backlog. Nothing downstream can block it, so a slow tracker never
  costs the recording a frame. Only when the backlog holds ``max_backlog``
  frames (the tracker is far behind) does it wait; a live camera then drops
  triggers, which the set assembler counts (``capture.dropped``).
* the **decode loop** (main thread): frames from the backlog -> set assembler
  (grouping by trigger index) -> :class:`rig.decode.Decoder` -> a ``scan``
  message on the lossless :class:`rig.stream.ScanServer` (waits for the
  worker's credit: backpressure) and a ``preview`` on the lossy publisher.
  The first scan with a point cloud carries the first frame's landmarks (given,
  or the simulated subject's true ones that lie on the scan:
  :class:`rig.pipeline.simulated.SimulatedSubject`);
  scans before it are skipped and counted (the tracker can't use them).
* a heartbeat thread reporting the counters to the service.

At the end (the source ran out, or ``stop`` was set) it finishes what was
captured (``drain``) or not (``abandoned`` counts the scans left), waits for the
worker's acks, tells the worker to stop, and reports ``done``.

The service process imports this module for :class:`SourceConfig`; what only
the decoder process needs (the decoder, the recorder, the simulated rig or the
devices of a source) is imported where a source is opened.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
import zmq

from rig.pipeline.modes import SourceMode
from rig.sim.clock import ClockKind
from rig.stream import (ChannelClosed, EventSender, HeartbeatThread, PreviewPublisher, ScanServer,
                        process_alive)

__all__ = ["SourceConfig", "run_source"]


@dataclass
class SourceConfig:
    """What the decoder process does (plain data: it crosses the process boundary).

    Attributes
    ----------
    events : str, the service's event endpoint
    preview : str, the service's preview endpoint
    mode : SourceMode (or its value): the simulated rig ("live"), the devices of ``rig_config`` ("hardware")
        or a recording ("replay")
    subject : dict, live: the simulated subject's description (:class:`rig.pipeline.simulated.SimulatedSubject`)
    n_sets : int, live: 3D frames to capture (None: until stopped)
    clock : ClockKind (or its value): "simulated" (as fast as rendering goes) or "realtime" (paced at the
        projector's period)
    seed : int, the simulated sensor's noise
    recording_path : str or None, live: record the raw frames here
    replay_path : str, replay: the recording
    rig_config : str, hardware: the rig configuration (:mod:`rig.config`)
    realtime : bool, replay at the recorded timing (else as fast as possible)
    speed : float, replay speed of the realtime mode (2: twice as fast)
    assembler_mode : "set" or "sliding"
    landmarks : dict iBUG number -> [x, y, z] mm, "scene" (the simulated subject's truth) or "auto" (none:
        the worker finds the face in the scans, :mod:`tracker.registration.autoinit`)
    landmark_sigma_mm : float or None, the given landmarks' error per axis, mm (None: the tracker's default)
    period_us, exposure_us : projector period and camera exposure, µs
    preview_every : int, publish a preview of every n-th scan
    max_backlog : int, frames the capture may run ahead of the decoder
    heartbeat_s : float, s
    drain : bool, at stop, decode and track what was captured (else leave it, counted)
    worker_wait_s : float, s, how long to wait for the tracking worker before capturing
    track : bool, stream scans to a tracking worker; False: record (and preview) only, no worker
    """

    events: str
    preview: str
    mode: SourceMode = SourceMode.simulated
    subject: dict = field(default_factory=dict)
    n_sets: int | None = 10
    clock: ClockKind = ClockKind.simulated
    seed: int = 0
    recording_path: str | None = None
    replay_path: str | None = None
    rig_config: str | None = None
    realtime: bool = False
    speed: float = 1.0
    assembler_mode: str = "set"
    landmarks: object = "scene"
    landmark_sigma_mm: float | None = None
    period_us: int = 8333
    exposure_us: float = 8000.0
    preview_every: int = 1
    max_backlog: int = 3000
    heartbeat_s: float = 0.5
    drain: bool = True
    worker_wait_s: float = 120.0
    track: bool = True

    def __post_init__(self):
        if self.mode not in tuple(SourceMode):
            raise ValueError(f"mode: expected 'live', 'hardware' or 'replay', got {self.mode!r}")
        if self.clock not in tuple(ClockKind):
            raise ValueError(f"clock: expected 'simulated' or 'realtime', got {self.clock!r}")
        self.mode, self.clock = SourceMode(self.mode), ClockKind(self.clock)


class _Capture(threading.Thread):
    """Frames -> recorder -> backlog."""

    def __init__(self, frames, recorder, backlog: deque, max_backlog: int, stop: threading.Event, stats: dict):
        super().__init__(name="capture", daemon=True)
        self.frames, self.recorder, self.backlog = frames, recorder, backlog
        self.max_backlog, self.stop_event, self.stats = max_backlog, stop, stats
        self.error: str | None = None
        self.done = threading.Event()

    def run(self) -> None:
        try:
            for frame in self.frames:
                host_time = time.time()
                if self.recorder is not None:
                    self.recorder.write(frame, host_time=host_time)
                    self.stats["recorded"] += 1
                self.stats["captured"] += 1
                while len(self.backlog) >= self.max_backlog and not self.stop_event.is_set():
                    self.stats["capture_waits"] += 1
                    time.sleep(0.005)
                self.backlog.append((frame, host_time))
                if self.stop_event.is_set():
                    break
        except Exception as exc:  # reported to the service, not swallowed: the session fails with it
            self.error = f"capture: {type(exc).__name__}: {exc}"
        finally:
            close = getattr(self.frames, "close", None)
            if close is not None:  # a generator over devices stops and closes them now, not when collected
                try:
                    close()
                except Exception as exc:  # the devices failed to stop: reported, the recording still closes
                    self.error = self.error or f"capture: stopping the devices: {type(exc).__name__}: {exc}"
            if self.recorder is not None:
                self.recorder.close()
            self.done.set()


def _live_frames(rig, spec, config: SourceConfig, stop: threading.Event):
    """Camera frames of the simulated rig through the device interface (:class:`rig.capture.CaptureLoop`)."""
    from rig.capture import CaptureLoop, frames_for_sets
    from rig.devices import CameraSettings, PatternSequence, TriggerMode
    from rig.patterns import fringe_patterns

    sequence = PatternSequence(exposure_us=int(config.period_us), period_us=int(config.period_us))
    settings = CameraSettings(exposure_us=float(config.exposure_us), trigger_mode=TriggerMode.external)
    total = frames_for_sets(config.n_sets, spec.n_patterns, config.assembler_mode)
    loop = CaptureLoop(rig.projector, rig.camera, fringe_patterns(spec), sequence, settings, spec,
                       mode=config.assembler_mode)
    loop.start()  # connects the devices, arms the camera, then starts the projector
    try:
        yield from loop.frames(total, stop)
    finally:
        loop.stop()


def _preview_image(texture: np.ndarray, step: int = 2) -> np.ndarray:
    """(H/step, W/step) uint8: the fringe-free texture, subsampled, clipped to 0..255 DN."""
    t = np.nan_to_num(np.asarray(texture, dtype=np.float32)[::step, ::step], nan=0.0)
    return np.clip(t, 0, 255).astype(np.uint8)


@dataclass
class _Opened:
    """A source opened in the decoder process: its frames, where they are recorded, what they are of."""

    calibration: object
    spec: object
    settings: dict
    frames: Iterator
    recorder: object = None
    subject: object = None  # the simulated subject (SimulatedSubject), whose truth gives the first landmarks
    hardware: object = None  # the hardware source's rig (rig.pipeline.hardware.HardwareRig)


def _recorder(config: SourceConfig, calibration, spec, settings: dict):
    """The recorder of a live source with a recording path (None without one)."""
    from rig.record import Recorder

    return Recorder(config.recording_path, calibration, spec, settings) if config.recording_path else None


def _open_simulated(config: SourceConfig, stop: threading.Event) -> _Opened:
    """The simulated rig looking at the configuration's subject."""
    from rig.patterns import PatternSpec
    from rig.hardware.factory import open_devices
    from rig.pipeline.simulated import SimulatedSubject

    subject = SimulatedSubject(config.subject)
    scene = subject.scene
    rig = open_devices(None, scene=scene, clock=config.clock, rng=config.seed).simulated_rig
    calibration = rig.calibration
    spec = PatternSpec()
    settings = {"source": "simulated", "subject": scene.description, "seed": config.seed,
                "pattern_sequence": {"exposure_us": int(config.period_us), "period_us": int(config.period_us)},
                "camera_settings": {"exposure_us": float(config.exposure_us), "trigger_mode": "external"},
                "devices": {"projector": "SimProjector", "camera": "SimCamera"},
                "assembler_mode": config.assembler_mode}
    recorder = _recorder(config, calibration, spec, settings)
    return _Opened(calibration, spec, settings, _live_frames(rig, spec, config, stop), recorder, subject)


def _open_hardware(config: SourceConfig, stop: threading.Event) -> _Opened:
    """The devices of the configuration's rig (its simulated backends look at the configuration's subject)."""
    from rig.pipeline.hardware import open_rig, rig_frames

    hardware = open_rig(config.rig_config, subject=config.subject, clock=config.clock, seed=config.seed)
    settings = {**hardware.settings, "assembler_mode": config.assembler_mode}
    recorder = _recorder(config, hardware.calibration, hardware.spec, settings)
    frames = rig_frames(hardware, config.n_sets, config.assembler_mode, stop)
    return _Opened(hardware.calibration, hardware.spec, settings, frames, recorder, hardware.subject, hardware)


def _open_replay(config: SourceConfig) -> _Opened:
    """The frames of the recording (its simulated subject too, when the first landmarks are to come from it)."""
    from rig.pipeline.simulated import SimulatedSubject
    from rig.record import Recording
    from rig.record.replay import replay_frames

    recording = Recording.open(config.replay_path)
    settings = dict(recording.settings)
    subject = None
    if config.landmarks == "scene" and settings.get("subject"):
        subject = SimulatedSubject(settings["subject"])
    frames = (replay_frames(recording, realtime=True, speed=config.speed) if config.realtime
              else replay_frames(recording))
    return _Opened(recording.calibration, recording.spec, settings, frames, subject=subject)


def _open_source(config: SourceConfig, stop: threading.Event) -> _Opened:
    if config.mode is SourceMode.simulated:
        return _open_simulated(config, stop)
    if config.mode is SourceMode.hardware:
        return _open_hardware(config, stop)
    return _open_replay(config)


class _Decoding:
    """What the decode loop does with each phase-shift set: decode it, stream it to the worker, count.

    The first scan streamed carries the first frame's landmarks (the tracker initializes on it);
    scans before one with a point cloud and at least 6 landmarks on it are skipped and counted.
    With ``landmarks="auto"`` the first scan with a point cloud goes without landmarks (the worker
    finds the face in it, or in a later one).
    Without tracking, only the sets a preview shows are decoded.
    """

    def __init__(self, config: SourceConfig, decoder, server, preview, stats: dict, stop_event, exposure_s: float,
                 subject):
        self.config, self.decoder, self.server, self.preview = config, decoder, server, preview
        self.stats, self.stop_event, self.exposure_s, self.subject = stats, stop_event, exposure_s, subject
        self.auto = config.landmarks == "auto"
        self.landmarks = None if config.landmarks in ("scene", "auto") else config.landmarks
        self.initialized = False
        self.n_scans = 0

    def sync_channel_stats(self) -> None:
        """The lossless channel's counters into the stats."""
        self.stats.update(unacked=self.server.unacked, **{k: self.server.stats[k] for k in ("sent", "resent", "acked")})

    def _decode(self, ps):
        t0 = time.perf_counter()
        scan = self.decoder.decode(ps.images)
        decode_ms = 1e3 * (time.perf_counter() - t0)
        self.stats["decoded"] += 1
        self.stats["decode_ms"] += decode_ms
        self.stats["decode_failed"] += int(not scan.status.ok)
        return scan, decode_ms

    def _publish_preview(self, ps, host_time: float, scan) -> None:
        self.preview.publish({"set_index": int(ps.index), "host_time": host_time,
                              "n_points": int(scan.status.n_points)},
                             {"texture": _preview_image(scan.texture),
                              "points": np.ascontiguousarray(scan.xyz[::8, ::8])})

    def _preview_only(self, ps, host_time: float) -> None:
        """Recording without tracking: decode just what the preview shows."""
        self.stats["untracked"] = self.stats.get("untracked", 0) + 1
        if self.stats["sets"] % max(1, self.config.preview_every):
            return
        scan, _ = self._decode(ps)
        self._publish_preview(ps, host_time, scan)
        self.stats.update(preview_published=self.preview.stats["published"],
                          preview_dropped=self.preview.stats["dropped"])

    def _first_landmarks(self, scan, set_time: float) -> dict | None:
        """The landmarks to initialize the tracker on this scan: the given ones, or the subject's on the scan."""
        if self.landmarks is None and scan.status.ok:
            return self.subject.landmarks_on_scan(set_time, scan.xyz)
        return self.landmarks

    def handle(self, ps, host_time: float) -> None:
        """One assembled set (``ps``, a :class:`rig.capture.PhaseSet`) read at ``host_time``."""
        self.stats["sets"] += 1
        if not self.config.track:
            return self._preview_only(ps, host_time)
        scan, decode_ms = self._decode(ps)
        set_time = float(np.mean(ps.timestamps)) + self.exposure_s / 2
        meta = {"set_index": int(ps.index), "set_time": set_time, "host_time": host_time,
                "trigger_indices": [int(i) for i in ps.trigger_indices],
                "timestamps": [float(t) for t in ps.timestamps], "ok": bool(scan.status.ok),
                "n_points": int(scan.status.n_points), "decode_ms": decode_ms}
        init = False
        if not self.initialized:
            lm = None if self.auto else self._first_landmarks(scan, set_time)
            if not scan.status.ok or not (self.auto or (lm and len(lm) >= 6)):
                self.stats["skipped_before_init"] += 1
                return
            if lm:
                meta["landmarks"] = {str(k): [float(c) for c in v] for k, v in lm.items()}
                if self.landmarks is not None and self.config.landmark_sigma_mm is not None:
                    meta["landmark_sigma_mm"] = float(self.config.landmark_sigma_mm)
            init = self.initialized = True
        arrays = {"xyz": scan.xyz, "texture": scan.texture, "quality": scan.quality}  # xyz: NaN where invalid
        try:
            self.server.send_scan(meta, arrays, init=init, stop=self.stop_event if not self.config.drain else None)
        except ChannelClosed:
            self.stats["abandoned"] += 1
            return
        self.n_scans += 1
        self.stats["scan_bytes"] += sum(a.nbytes for a in arrays.values())
        if self.n_scans % max(1, self.config.preview_every) == 0:
            self._publish_preview(ps, host_time, scan)
        self.sync_channel_stats()
        self.stats.update(preview_published=self.preview.stats["published"],
                          preview_dropped=self.preview.stats["dropped"])

    def _sync_assembler_stats(self, assembler) -> None:
        self.stats.update({k: int(v) for k, v in _assembler_stats(assembler).items() if k in self.stats})

    def run(self, capture: "_Capture", backlog: deque, assembler, local_stop: threading.Event, parent_pid) -> None:
        """Decode the backlog until the capture is done (or, without ``drain``, stopped), then what the
        assembler still holds.

        Raises
        ------
        RuntimeError
            The service process is gone (the capture is stopped first).
        """
        host_time = time.time()
        while True:
            if not local_stop.is_set() and self.stop_event.is_set():
                local_stop.set()
            if not process_alive(parent_pid):
                local_stop.set()
                raise RuntimeError("the service process is gone")
            if not backlog:
                if capture.done.is_set() and not backlog:
                    break
                self.server.poll(0.005)
                self.sync_channel_stats()
                continue
            if local_stop.is_set() and not self.config.drain:
                self.stats["abandoned"] += len(backlog)
                backlog.clear()
                continue
            frame, host_time = backlog.popleft()
            self.stats["backlog"] = len(backlog)
            self.stats["last_capture"] = host_time
            for ps in assembler.push(frame):
                self.handle(ps, host_time)
            self._sync_assembler_stats(assembler)
        if hasattr(assembler, "finish"):
            for ps in assembler.finish():
                self.handle(ps, host_time)
            self._sync_assembler_stats(assembler)


def _wait_for_worker(config: SourceConfig, server, stop_event, parent_pid) -> None:
    """Capture starts once a tracking worker is there (a session starts ready to track).

    Raises
    ------
    RuntimeError
        The service process is gone, or (unless stopped meanwhile) no worker came within ``worker_wait_s``.
    """
    deadline = time.monotonic() + config.worker_wait_s
    while (config.track and not server.worker_connected and time.monotonic() < deadline
           and not stop_event.is_set()):
        server.poll(0.05)
        if not process_alive(parent_pid):
            raise RuntimeError("the service process is gone")
    if not stop_event.is_set() and config.track and not server.worker_connected:
        raise RuntimeError(f"no tracking worker connected within {config.worker_wait_s} s")


def _new_stats() -> dict:
    """The decoder process's counters, reported in its heartbeats and at the end."""
    return {"captured": 0, "recorded": 0, "capture_waits": 0, "sets": 0, "decoded": 0, "decode_failed": 0,
            "decode_ms": 0.0, "sent": 0, "resent": 0, "acked": 0, "unacked": 0, "backlog": 0,
            "skipped_before_init": 0, "abandoned": 0, "preview_published": 0, "preview_dropped": 0,
            "malformed": 0, "dropped": 0, "duplicated": 0, "out_of_order": 0, "incomplete_sets": 0,
            "capture_started": 0.0, "last_capture": 0.0}


def run_source(config: SourceConfig, stop_event, parent_pid: int | None = None) -> None:
    """The decoder process's main function.

    Parameters
    ----------
    config : SourceConfig
    stop_event : an Event (``is_set()``); set to stop capturing (the command sets it on SIGTERM)
    parent_pid : int or None; the process stops capturing when this process is gone
    """
    context = zmq.Context()
    stats = _new_stats()
    events = EventSender(context, config.events, timeout_s=30.0)
    server = ScanServer(context, heartbeat_s=config.heartbeat_s)
    preview = PreviewPublisher(context, config.preview)
    beat = HeartbeatThread(context, config.events, "decoder", config.heartbeat_s, stats=lambda: stats).start()
    local_stop = threading.Event()
    capture = None
    try:
        events.send("control", {"command": "ready", "scans": server.endpoint, "pid": os.getpid()})
        from rig.capture import SetAssembler
        from rig.decode import Decoder

        source = _open_source(config, local_stop)
        exposure_s = float(source.settings.get("camera_settings", {}).get("exposure_us", config.exposure_us)) * 1e-6
        decoder = Decoder(source.calibration, source.spec)
        assembler = SetAssembler(source.spec.n_patterns, source.spec.shifts, mode=config.assembler_mode)
        if config.landmarks == "scene" and source.subject is None and config.track:
            raise ValueError("landmarks: 'scene' needs a simulated subject (live, or a recording of one); "
                             "give the first frame's landmarks")
        _wait_for_worker(config, server, stop_event, parent_pid)
        if stop_event.is_set():
            source.frames = iter(())  # stopped before the capture began: nothing to capture
            if source.recorder is not None:
                source.recorder.close()
                source.recorder = None
        backlog: deque = deque()
        stats["capture_started"] = time.time()
        stats["scan_bytes"] = 0
        capture = _Capture(source.frames, source.recorder, backlog, config.max_backlog, local_stop, stats)
        capture.start()
        work = _Decoding(config, decoder, server, preview, stats, stop_event, exposure_s, source.subject)
        work.run(capture, backlog, assembler, local_stop, parent_pid)
        if capture.error:
            raise RuntimeError(capture.error)
        if source.hardware is not None:
            stats["hardware"] = source.hardware.report()
        drained = server.drain(stop=None if config.drain else stop_event)
        work.sync_channel_stats()
        stats.update(malformed=server.stats["malformed"])
        # a worker that connects after this never hears it: "done" says so, and the service stops that one
        worker_stopped = server.send_control("stop")
        events.send("control", {"command": "done", "drained": drained, "stats": dict(stats),
                                "previews_made": preview.made, "worker_stopped": worker_stopped})
    except Exception as exc:  # the service must learn why the session failed; then the process ends
        local_stop.set()
        try:
            events.send("control", {"command": "error", "error": f"{type(exc).__name__}: {exc}",
                                    "traceback": traceback.format_exc()[-4000:], "stats": dict(stats)})
        except ChannelClosed:
            pass
        raise
    finally:
        local_stop.set()
        if capture is not None:
            capture.join(timeout=10.0)
        beat.stop()
        for s in (preview, server, events):
            s.close()
        context.term()


def main(argv=None) -> int:
    """``python -m rig.pipeline.source CONFIG_JSON``: run the decoder process (SIGTERM stops the capture)."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m rig.pipeline.source CONFIG_JSON", file=sys.stderr)
        return 2
    config = SourceConfig(**json.loads(args[0]))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    try:
        run_source(config, stop, parent_pid=os.getppid())
    except Exception:  # already reported to the service by run_source
        return 1
    return 0


def _assembler_stats(assembler) -> dict:
    st = getattr(assembler, "stats", {})
    if hasattr(st, "as_dict"):
        st = st.as_dict()
    return dict(st)


if __name__ == "__main__":
    sys.exit(main())
