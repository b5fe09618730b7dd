"""The live / replay pipeline across OS processes, supervised from one object.

::

    service process (Pipeline: one supervisor thread)
      ├─ decoder process (subprocess: python -m rig.pipeline.source)
      │     capture thread: rig or recording -> Recorder -> backlog
      │     decode loop: SetAssembler -> Decoder -> ScanServer (lossless) + PreviewPublisher (lossy)
      └─ tracking worker (subprocess: python -m tracker.worker), restarted when it dies
            ScanClient -> Tracker -> results + heartbeats -> the service's EventReceiver

The supervisor thread owns every socket of the service side: it receives
results (written by :class:`rig.pipeline.results.ResultsWriter`), heartbeats and
previews; it restarts the worker when its process has exited or its heartbeats
stopped for ``heartbeat_timeout_s`` (SIGKILL first if it still runs); the
decoder process then sends the new worker the session's first scan (with the
landmarks: it re-initializes) and every scan not acked, so no 3D frame is lost.

:meth:`Pipeline.start` and :meth:`Pipeline.stop` return at once (usable from a
web service's event loop or another thread); :meth:`Pipeline.status` is a
:class:`~rig.pipeline.status.PipelineStatus`; :meth:`Pipeline.subscribe` gives a queue of ``preview``,
``result`` and ``status`` events and :meth:`Pipeline.add_listener` a callback
(called from the supervisor thread: keep it short).
"""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import zmq

from rig.pipeline.modes import SourceMode
from rig.sim.clock import ClockKind
from rig.pipeline.results import ResultsError, ResultsWriter, load_results
from rig.pipeline.status import DropFigures, LatencyFigures, PipelineStatus, ResidualFigures, WorkerFigures
from rig.stream import EventReceiver, PreviewSubscriber

__all__ = ["Pipeline", "PipelineError", "Event", "Subscription"]


class PipelineError(RuntimeError):
    """A pipeline that can't start or failed."""


@dataclass(frozen=True)
class Event:
    """One event for subscribers.

    kind : "preview" (data: set_index, host_time, n_points, texture (h, w) uint8, points (h', w', 3) float32
    mm subsampled scan), "result" (data: set_index, vertices (N, 3) float32 or None, faces on the first one,
    residual_rms_mm, latency_ms, failed, recovered, generation, parameters), "status" (data:
    ``Pipeline.status().to_dict()``), "state" (data: {"state": ...}).
    """

    kind: str
    data: Mapping


class Subscription:
    """A bounded queue of events; when it is full, the oldest events are dropped and counted."""

    def __init__(self, kinds, maxsize: int):
        self.kinds = frozenset(kinds)
        self._queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self.dropped = 0
        self.closed = False

    def _put(self, event: Event) -> None:
        if self.closed or event.kind not in self.kinds:
            return
        while True:
            try:
                self._queue.put_nowait(event)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

    def get(self, timeout: float | None = None) -> Event | None:
        """The next event, or None after ``timeout`` s."""
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        self.closed = True


def _percentile(values, q: float) -> float | None:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if len(values) else None


class Pipeline:
    """Capture (or replay) -> decode -> stream -> track -> results, in separate OS processes.

    Parameters
    ----------
    source : "simulated" (the simulated rig with a synthetic subject), "hardware" (the devices of ``rig_config``)
        or the path of a recording to replay
    rig_config : path, hardware: the rig configuration (:mod:`rig.config`; ``projector.transport: emulated`` and
        ``camera.device_class: BaslerCamEmu`` for dry runs). Tracking from devices that aren't the simulated ones
        needs ``landmarks`` given or ``"auto"`` (``"scene"`` is the simulated subject's truth).
    n_sets : int, live: 3D frames to capture (None: until :meth:`stop`)
    subject : dict, live: the simulated subject's description (:class:`rig.pipeline.simulated.SimulatedSubject`;
        default a smile)
    clock : ClockKind or its value: "simulated" (as fast as rendering goes) or "realtime" (the projector's period)
    recording_path : path or None, live: record the raw frames here (HDF5, rig.record layout)
    results_path : path or None, write the tracked meshes here (:mod:`rig.pipeline.results`)
    landmarks : mapping iBUG number -> [x, y, z] mm on the first frame, "scene" (the simulated subject's truth)
        or "auto" (the tracking worker finds the face in the scans itself)
    landmark_sigma_mm : float or None, the given landmarks' error per axis, mm: the tracker weighs them by it
        (None: its default, 2 mm)
    mode : "set" or "sliding" (3D frames per set, or one per camera frame)
    realtime : bool, replay at the recorded timing
    speed : float, replay speed with ``realtime`` (0.5: half the recorded rate)
    seed : int, simulated sensor noise
    heartbeat_s, heartbeat_timeout_s : float, s: heartbeat period; a worker silent this long is restarted
    worker_start_timeout_s : float, s, grace for a new worker's first heartbeat
    max_restarts : int, worker restarts before the session fails
    window : int, scans the decoder may send ahead of the worker
    worker_delay_s : float, extra seconds per scan in the worker (a slower tracker, for tests)
    preview_every : int, a preview of every n-th scan
    drain : bool, at stop, track what was already captured (True) or leave it (counted as abandoned)
    track : bool, track the scans (a worker process); False: record and preview only (live with a recording)
    """

    def __init__(self, source: str = "simulated", *, n_sets: int | None = 10, subject: dict | None = None,
                 clock: ClockKind | str = ClockKind.simulated, recording_path=None, results_path=None, landmarks="scene",
                 mode: str = "set", realtime: bool = False, speed: float = 1.0, seed: int = 0, heartbeat_s: float = 0.5,
                 heartbeat_timeout_s: float = 5.0, worker_start_timeout_s: float = 60.0, max_restarts: int = 5,
                 window: int = 2, worker_delay_s: float = 0.0, preview_every: int = 1, drain: bool = True,
                 track: bool = True, rig_config=None, landmark_sigma_mm: float | None = None):
        if mode not in ("set", "sliding"):
            raise PipelineError(f"mode: expected 'set' or 'sliding', got {mode!r}")
        if clock not in tuple(ClockKind):
            raise PipelineError(f"clock: expected 'simulated' or 'realtime', got {clock!r}")
        if not (speed > 0 and math.isfinite(speed)):
            raise PipelineError(f"speed: expected a positive replay speed, got {speed}")
        if n_sets is not None and (not isinstance(n_sets, int) or n_sets < 1):
            raise PipelineError(f"n_sets: expected an int >= 1 or None, got {n_sets!r}")
        if landmark_sigma_mm is not None and not (landmark_sigma_mm > 0 and math.isfinite(landmark_sigma_mm)):
            raise PipelineError(f"landmark_sigma_mm: expected a positive number of mm or None, got {landmark_sigma_mm!r}")
        if not (landmarks in ("scene", "auto") or isinstance(landmarks, Mapping)):
            raise PipelineError(f"landmarks: expected a mapping iBUG number -> [x, y, z], 'scene' or 'auto', got "
                                f"{landmarks!r}")
        self.source_mode, replay_path, rig_config = self._source_of(source, rig_config, landmarks, track)
        for name, p in (("recording_path", recording_path), ("results_path", results_path)):
            if p is not None and not Path(p).parent.is_dir():
                raise PipelineError(f"{name}: the folder {Path(p).parent} does not exist")
        if not track and (self.source_mode is SourceMode.replay or recording_path is None):
            raise PipelineError("track: False records without tracking: it needs a live source (simulated or "
                                "hardware) and a recording_path")
        if recording_path is not None and self.source_mode is SourceMode.replay:
            raise PipelineError("recording_path: a replay doesn't record again (the recording is its source)")
        self.recording_path = None if recording_path is None else str(recording_path)
        self.results_path = None if results_path is None else str(results_path)
        lm = landmarks if landmarks in ("scene", "auto") else {str(k): [float(c) for c in v] for k, v in landmarks.items()}
        self._config = dict(mode=self.source_mode, subject=dict(subject or {}), n_sets=n_sets, clock=ClockKind(clock), seed=int(seed),
                            recording_path=self.recording_path, replay_path=None if replay_path is None else str(replay_path),
                            rig_config=rig_config,
                            realtime=bool(realtime), speed=float(speed), assembler_mode=mode, landmarks=lm,
                            landmark_sigma_mm=None if landmark_sigma_mm is None else float(landmark_sigma_mm),
                            preview_every=int(preview_every),
                            heartbeat_s=float(heartbeat_s), drain=bool(drain), track=bool(track))
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.worker_start_timeout_s = float(worker_start_timeout_s)
        self.max_restarts = int(max_restarts)
        self.window = int(window)
        self.worker_delay_s = float(worker_delay_s)
        self._lock = threading.RLock()  # listeners may call status() from inside an event
        self._state = "created"
        self._error: str | None = None
        self._thread: threading.Thread | None = None
        self._stop_requested = threading.Event()
        self._source_proc = None
        self._source_ready = False
        self._scans_endpoint: str | None = None  # the decoder's scan channel, once it is ready
        self._worker: subprocess.Popen | None = None
        self._subscriptions: list[Subscription] = []
        self._listeners: list[Callable[[Event], None]] = []
        self._source_stats: dict = {}
        self._worker_stats: dict = {}
        self._restarts = 0
        self._worker_pids: list[int] = []
        self._results: dict[int, dict] = {}
        self._latencies: deque = deque(maxlen=10000)
        self._residuals: deque = deque(maxlen=10000)
        self._result_times: deque = deque(maxlen=10000)
        self._n_results = 0
        self._n_duplicates = 0
        self._n_failed = 0
        self._preview_stats = {"received": 0, "dropped": 0, "malformed": 0}
        self._event_stats = {"received": 0, "malformed": 0}
        self._faces: np.ndarray | None = None
        self._last_good: dict | None = None
        self._last_good_index = -1
        self._tmp = None
        self._t_start: float | None = None
        self._t_end: float | None = None
        self._first_result: float | None = None
        self._done: dict | None = None

    @classmethod
    def _source_of(cls, source: str, rig_config, landmarks, track: bool) -> tuple[SourceMode, Path | None, str | None]:
        """The source mode, the recording to replay and the checked rig configuration of ``source``."""
        if rig_config is not None and source != "hardware":
            raise PipelineError(f"rig_config: only the 'hardware' source takes a rig configuration, source is "
                                f"{source!r}")
        if source == "simulated":
            return SourceMode.simulated, None, None
        if source == "hardware":
            return SourceMode.hardware, None, cls._check_rig_config(rig_config, landmarks, track)
        replay_path = Path(source)
        if not replay_path.is_file():
            raise PipelineError(f"source: expected 'simulated' or a recording file, {replay_path} does not exist")
        from rig.record.recording import RecordingError, check_not_truncated

        try:
            check_not_truncated(replay_path)  # its missing frames would be lost without a word
        except RecordingError as exc:
            raise PipelineError(f"source: {exc}") from exc
        return SourceMode.replay, replay_path, None

    @staticmethod
    def _check_rig_config(rig_config, landmarks, track: bool) -> str:
        """The rig configuration's path, checked here so that a bad one fails at once, naming the field."""
        from rig.config import CameraBackend, RigConfigError, load_rig_config

        if rig_config is None:
            raise PipelineError("rig_config: the 'hardware' source needs a rig configuration file, got none")
        try:
            config = load_rig_config(rig_config)
        except RigConfigError as exc:
            raise PipelineError(str(exc)) from exc
        if track and landmarks == "scene" and config.camera.backend is not CameraBackend.simulated:
            raise PipelineError("landmarks: tracking from the rig needs the first frame's landmarks (iBUG number -> "
                                "[x, y, z] mm) or 'auto'; 'scene' is the simulated subject's truth. Give them, "
                                "let the tracker find the face (landmarks='auto'), or record without tracking "
                                "(track=False)")
        return str(Path(rig_config).resolve())

    # ---------------------------------------------------------------------------------------- public
    @property
    def state(self) -> str:
        return self._state

    @property
    def worker_pid(self) -> int | None:
        """The current tracking worker's process id (None when none runs)."""
        w = self._worker
        return None if w is None or w.poll() is not None else w.pid

    @property
    def faces(self) -> np.ndarray | None:
        """(F, 3) int32, the tracked fine mesh's triangles, once the first result came."""
        return self._faces

    def start(self) -> "Pipeline":
        """Start the processes and return at once (see :attr:`state` and :meth:`status`)."""
        with self._lock:
            if self._state != "created":
                raise PipelineError(f"start: a pipeline starts once, this one is {self._state}")
            self._set_state("starting")
        self._t_start = time.time()
        self._thread = threading.Thread(target=self._supervise, name="pipeline-supervisor", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Ask the session to stop capturing (returns at once); with ``drain`` the captured frames are still tracked."""
        self._stop_requested.set()
        with self._lock:
            if self._state in ("starting", "running"):
                self._set_state("stopping")
        self._signal_source()

    def _signal_source(self) -> None:
        # only once the decoder process said "ready": its SIGTERM handler is installed by then
        proc = self._source_proc
        if self._source_ready and self._stop_requested.is_set() and proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until the session has finished or failed; True when it has."""
        if self._thread is None:
            return self._state in ("finished", "failed")
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def subscribe(self, kinds=("preview", "result", "status", "state"), maxsize: int = 64) -> Subscription:
        """A queue of events of these kinds (bounded: the oldest are dropped and counted when it is full)."""
        sub = Subscription(kinds, maxsize)
        with self._lock:
            self._subscriptions.append(sub)
        return sub

    def unsubscribe(self, subscription: Subscription) -> None:
        subscription.close()
        with self._lock:
            if subscription in self._subscriptions:
                self._subscriptions.remove(subscription)

    def add_listener(self, callback: Callable[[Event], None]) -> None:
        """Call ``callback(event)`` for every event, from the supervisor thread (keep it short)."""
        with self._lock:
            self._listeners.append(callback)

    def results(self):
        """The results file's content (:class:`rig.pipeline.results.TrackedResults`), after the session."""
        if self.results_path is None:
            raise PipelineError("results: this pipeline has no results_path")
        return load_results(self.results_path)

    def status(self) -> PipelineStatus:
        """The session's live figures."""
        with self._lock:
            s = dict(self._source_stats)
            w = dict(self._worker_stats)
            now = time.time()
            recent = [t for t in self._result_times if now - t <= 2.0]
            elapsed = (self._t_end or now) - self._t_start if self._t_start else 0.0
            span = (self._result_times[-1] - self._first_result) if len(self._result_times) > 1 else 0.0
            started = s.get("capture_started") or 0.0
            last_capture = s.get("last_capture") or 0.0
            cap_span = last_capture - started if started and last_capture else 0.0
            # the decoder's counts come with its heartbeats (every heartbeat_s), the results as they are
            # tracked: a scan with a result was decoded and sent, whatever the last heartbeat said
            sent = max(int(s.get("sent", 0)), len(self._results))
            return PipelineStatus(
                state=self._state,
                error=self._error,
                source=self.source_mode,
                elapsed_s=elapsed,
                frames_captured=int(s.get("captured", 0)),
                frames_recorded=int(s.get("recorded", 0)),
                sets=max(int(s.get("sets", 0)), sent),
                scans_sent=sent,
                untracked_sets=int(s.get("untracked", 0)),
                tracking=bool(self._config["track"]),
                results=len(self._results),
                failed_frames=self._n_failed,
                decode_failed=int(s.get("decode_failed", 0)),
                fps=(len(self._result_times) - 1) / span if span > 0 else 0.0,
                fps_recent=len(recent) / 2.0,
                capture_fps=(int(s.get("captured", 0)) / cap_span) if cap_span > 0 else 0.0,
                decode_fps=(int(s.get("decoded", 0)) / cap_span) if cap_span > 0 else 0.0,
                decode_ms_mean=(s.get("decode_ms", 0.0) / s["decoded"]) if s.get("decoded") else None,
                latency_ms=LatencyFigures(p50=_percentile(self._latencies, 50), p99=_percentile(self._latencies, 99),
                                          last=self._latencies[-1] if self._latencies else None),
                residual_rms_mm=ResidualFigures(last=self._residuals[-1] if self._residuals else None,
                                                median=_percentile(self._residuals, 50)),
                drops=self._drops(s, w, sent),
                scan_mb=float(s.get("scan_bytes", 0)) / 1e6,
                backlog=int(s.get("backlog", 0)),
                unacked=int(s.get("unacked", 0)),
                resent=int(s.get("resent", 0)),
                worker=WorkerFigures(pid=self.worker_pid, restarts=self._restarts, pids=tuple(self._worker_pids),
                                     stats=w),
                recording_path=self.recording_path,
                results_path=self.results_path,
                hardware=s.get("hardware"),
            )

    def _drops(self, s: dict, w: dict, sent: int) -> DropFigures:
        """The drop counts of the decoder's (``s``) and the worker's (``w``) stats and the service side's."""
        return DropFigures(
            capture_dropped=int(s.get("dropped", 0)), duplicated=int(s.get("duplicated", 0)),
            out_of_order=int(s.get("out_of_order", 0)), incomplete_sets=int(s.get("incomplete_sets", 0)),
            lossless=max(0, sent - len(self._results)) if self._state == "finished" else None,
            abandoned=int(s.get("abandoned", 0)), skipped_before_init=int(s.get("skipped_before_init", 0)),
            preview=int(self._preview_stats["dropped"]) + int(s.get("preview_dropped", 0)),
            preview_queue=sum(sub.dropped for sub in self._subscriptions),
            malformed=int(self._event_stats["malformed"]) + int(self._preview_stats["malformed"])
            + int(w.get("malformed", 0)) + int(s.get("malformed", 0)),
            duplicate_results=self._n_duplicates)

    # ---------------------------------------------------------------------------------------- internals
    def _set_state(self, state: str, error: str | None = None) -> None:
        self._state = state
        if error is not None:
            self._error = error
        self._emit(Event("state", {"state": state, "error": self._error}))

    def _emit(self, event: Event) -> None:
        for sub in list(self._subscriptions):
            sub._put(event)
        for fn in list(self._listeners):
            fn(event)

    def _spawn_worker(self, scans: str, events: str) -> None:
        cmd = [sys.executable, "-m", "tracker.worker", "--scans", scans, "--results", events,
               "--window", str(self.window), "--heartbeat-s", str(self._config["heartbeat_s"]),
               "--generation", str(self._restarts), "--parent-pid", str(os.getpid())]
        if self.worker_delay_s > 0:
            cmd += ["--delay-s", str(self.worker_delay_s)]
        if self._last_good is not None:
            # a restarted worker carries on from the last frame tracked, not from the first frame's pose
            if self._tmp is None:
                self._tmp = tempfile.TemporaryDirectory(prefix="facetrack-pipeline-")
            path = Path(self._tmp.name) / f"resume_{self._restarts}.npz"
            np.savez(path, **self._last_good)
            cmd += ["--resume", str(path)]
        self._worker = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
        self._worker_pids.append(self._worker.pid)
        self._worker_started = time.monotonic()
        self._last_worker_beat = None

    def _kill_worker(self) -> None:
        w = self._worker
        if w is not None and w.poll() is None:
            w.send_signal(signal.SIGKILL)
            w.wait(timeout=10)

    def _supervise(self) -> None:
        """The supervisor thread: start the decoder process, handle its events until it is done, end the session."""
        # imported here, not with the package: the decoder process runs ``python -m rig.pipeline.source``, and
        # runpy warns when the package's import has already imported the module it is about to run
        from rig.pipeline.source import SourceConfig

        context = zmq.Context()
        writer = events = previews = None
        try:
            events = EventReceiver(context)
            previews = PreviewSubscriber(context)
            if self.results_path is not None:
                writer = ResultsWriter(self.results_path, session={k: v for k, v in self._config.items()
                                                                    if k != "landmarks"})
            config = SourceConfig(events=events.endpoint, preview=previews.endpoint, **self._config)
            self._source_proc = subprocess.Popen([sys.executable, "-m", "rig.pipeline.source",
                                                  json.dumps(asdict(config))], stdin=subprocess.DEVNULL)
            self._run_session(events, previews, writer)
            self._end_session(events, previews, writer)
        except Exception as exc:  # the session fails with the reason in its status; the thread ends
            self._t_end = time.time()
            self._set_state("failed", f"{type(exc).__name__}: {exc}")
        finally:
            self._kill_worker()
            self._end_source()
            if writer is not None:
                try:
                    writer.close()
                except ResultsError as exc:  # what was flushed stays in the file
                    if self._state != "failed":
                        self._set_state("failed", str(exc))
            for sock in (events, previews):
                if sock is not None:
                    sock.close()
            context.term()
            if self._tmp is not None:
                self._tmp.cleanup()
            self._emit(Event("status", self.status().to_dict()))

    def _run_session(self, events, previews, writer) -> None:
        """Handle events and previews, and watch the processes, until the decoder process is done."""
        poller = zmq.Poller()
        poller.register(events.socket, zmq.POLLIN)
        poller.register(previews.socket, zmq.POLLIN)
        last_status = 0.0
        while True:
            ready = dict(poller.poll(100))
            finished = events.socket in ready and self._read_events(events, writer)
            if previews.socket in ready:
                self._read_previews(previews)
            if finished:
                return
            self._check_processes(self._scans_endpoint, events.endpoint)
            if writer is not None:
                writer.flush_if_due()  # a block of results waits no longer than its flush interval
            now = time.monotonic()
            if now - last_status > 0.5:
                last_status = now
                self._emit(Event("status", self.status().to_dict()))

    def _read_events(self, events, writer) -> bool:
        """Handle up to 64 queued events (results, heartbeats, the decoder's control); True once it is done."""
        finished = False
        for _ in range(64):
            msg = events.recv(0)
            if msg is None:
                if not events.socket.poll(0):
                    break
                continue
            if msg.kind == "result":
                self._on_result(msg, writer)
            elif msg.kind == "heartbeat":
                self._on_heartbeat(msg.meta)
            elif msg.kind == "control":
                finished = self._on_control(msg.meta, events.endpoint) or finished
            with self._lock:
                self._event_stats = dict(events.stats)
        return finished

    def _on_heartbeat(self, meta) -> None:
        with self._lock:
            if meta.get("role") == "worker":
                if self._worker is not None and meta.get("pid") == self._worker.pid:
                    self._last_worker_beat = time.monotonic()
                    self._worker_stats = dict(meta.get("stats") or {})
            elif meta.get("role") == "decoder":
                self._source_stats.update(meta.get("stats") or {})

    def _on_control(self, meta, events_endpoint: str) -> bool:
        """The decoder process's ``ready`` (start the worker), ``done`` (True) or ``error`` (PipelineError)."""
        command = meta.get("command")
        if command == "ready" and self._scans_endpoint is None:
            self._scans_endpoint = str(meta["scans"])
            self._source_ready = True
            self._signal_source()
            # a stop asked before the decoder was ready: it captures nothing, so no worker is started
            if self._config["track"] and not self._stop_requested.is_set():
                self._spawn_worker(self._scans_endpoint, events_endpoint)
            if not self._stop_requested.is_set():
                self._set_state("running")
        elif command == "done":
            with self._lock:
                self._source_stats.update(meta.get("stats") or {})
            self._done = dict(meta)
            return True
        elif command == "error":
            with self._lock:
                self._source_stats.update(meta.get("stats") or {})
            raise PipelineError(f"decoder process: {meta.get('error')}")
        return False

    def _read_previews(self, previews, timeout_s: float = 0.0) -> None:
        """Emit the previews queued (waiting up to ``timeout_s`` for the first)."""
        wait = timeout_s
        while (msg := previews.recv(wait)) is not None:
            wait = 0.0
            self._emit(Event("preview", {**dict(msg.meta), "texture": np.array(msg.arrays["texture"]),
                                         "points": np.array(msg.arrays["points"]) if "points" in msg.arrays
                                         else None}))
        with self._lock:
            self._preview_stats = dict(previews.stats)

    def _last_previews(self, previews, timeout_s: float = 2.0) -> None:
        """After the decoder process exited: the previews it made that are still on their way.

        Its "done" (on the event channel) says how many it made, and comes on another connection than the
        previews, unordered with them: its last previews often arrive after it. The process lingers on
        its publisher until they left, so they come within moments; what doesn't is counted as dropped.
        """
        made = int((self._done or {}).get("previews_made", 0))
        deadline = time.monotonic() + timeout_s
        while previews.outstanding(made) and time.monotonic() < deadline:
            self._read_previews(previews, timeout_s=0.05)
        previews.give_up(made)
        with self._lock:
            self._preview_stats = dict(previews.stats)

    def _end_session(self, events, previews, writer) -> None:
        """After the decoder's ``done``: the worker's last results, both processes' exits, the last previews,
        the results file closed."""
        # The decoder is done and has told the worker to stop. The worker's last results come on
        # their own connection, which ZeroMQ doesn't order with the decoder's "done": read them
        # until the worker has exited and nothing more is queued. A worker the decoder's stop didn't
        # reach (started just before a stop, it connected after the decoder ended) was sent no scan:
        # nobody else would tell it to stop, so it is stopped now.
        if not self._done.get("worker_stopped", True):
            self._kill_worker()
        deadline = time.monotonic() + 15.0
        while self._worker is not None and self._worker.poll() is None and time.monotonic() < deadline:
            self._read_results(events, writer, timeout_s=0.1)
            self._read_previews(previews)
        if self._worker is not None and self._worker.poll() is None:
            self._kill_worker()
        while self._read_results(events, writer, timeout_s=0.2):
            pass
        try:
            self._source_proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self._source_proc.kill()
        self._last_previews(previews)
        if writer is not None:
            writer.close()
        self._t_end = time.time()
        self._set_state("finished")

    def _end_source(self) -> None:
        """SIGTERM the decoder process if it still runs (SIGKILL when it doesn't end within 10 s)."""
        proc = self._source_proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)

    def _read_results(self, events, writer, timeout_s: float) -> int:
        """Handle the results queued on ``events`` (after the decoder's "done"); returns how many came."""
        n = 0
        while (msg := events.recv(timeout_s if n == 0 else 0.0)) is not None or events.socket.poll(0):
            if msg is not None and msg.kind == "result":
                self._on_result(msg, writer)
                n += 1
        return n

    def _check_processes(self, scans_endpoint, events_endpoint) -> None:
        if self._source_proc is not None and self._source_proc.poll() is not None:
            raise PipelineError(f"decoder process exited with code {self._source_proc.returncode} before it was done")
        if self._worker is None or scans_endpoint is None:
            return
        now = time.monotonic()
        dead = self._worker.poll() is not None
        beat = self._last_worker_beat
        silent = (now - beat > self.heartbeat_timeout_s) if beat is not None else (
            now - self._worker_started > self.worker_start_timeout_s)
        if dead or silent:
            if self._restarts >= self.max_restarts:
                raise PipelineError(f"the tracking worker died {self._restarts + 1} times; giving up")
            self._kill_worker()
            with self._lock:
                self._restarts += 1
            self._spawn_worker(scans_endpoint, events_endpoint)

    def _on_result(self, msg, writer) -> None:
        meta = dict(msg.meta)
        index = int(meta["set_index"])
        latency_ms = 1e3 * (time.time() - float(meta["host_time"]))
        with self._lock:
            if index in self._results:
                self._n_duplicates += 1
                return
            self._results[index] = {"generation": meta.get("generation"), "failed": meta.get("failed")}
            now = time.time()
            if self._first_result is None:
                self._first_result = now
            self._result_times.append(now)
            self._latencies.append(latency_ms)
            rms = meta.get("residual_rms_mm")
            if rms is not None and math.isfinite(rms) and not meta.get("failed"):
                self._residuals.append(float(rms))
            self._n_failed += int(bool(meta.get("failed")))
            if "faces" in msg.arrays and self._faces is None:
                self._faces = np.array(msg.arrays["faces"])
            if not meta.get("failed") and index > self._last_good_index and "rotation" in msg.arrays:
                self._last_good_index = index
                self._last_good = {k: np.array(msg.arrays[k]) for k in
                                   ("parameters", "rotation", "translation", "fine_vertices")}
        if writer is not None:
            writer.write(meta, msg.arrays, latency_ms)
        fine = msg.arrays.get("fine_vertices")
        self._emit(Event("result", {
            "set_index": index, "set_time": meta.get("set_time"), "latency_ms": latency_ms,
            "residual_rms_mm": meta.get("residual_rms_mm"), "inlier_fraction": meta.get("inlier_fraction"),
            "failed": bool(meta.get("failed")), "recovered": bool(meta.get("recovered")),
            "generation": meta.get("generation"), "message": meta.get("message", ""),
            "vertices": None if fine is None or len(fine) == 0 else np.array(fine),
            "faces": np.array(msg.arrays["faces"]) if "faces" in msg.arrays else None,
            "parameters": None if "parameters" not in msg.arrays else np.array(msg.arrays["parameters"]),
            "timing_ms": meta.get("timing_ms", {})}))
