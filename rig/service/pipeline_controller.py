"""The service's controller over :class:`rig.pipeline.Pipeline` (capture/replay -> decode -> stream -> track).

One :class:`PipelineRun` per run: it builds a ``Pipeline`` from the service's
:class:`~rig.service.controller.Job`, forwards the pipeline's events (previews
with their subsampled point clouds, tracked meshes) to the service's
:class:`~rig.service.controller.LiveSink`, maps ``Pipeline.status()`` to
:class:`~rig.service.controller.RunStatus`, and ends a live run after
``job.duration_s`` of capture (counted from its first frame). When the pipeline
has finished, a run of the simulated subject gets its skin markers added to the results file (``/markers``,
``/marker_truth``, attribute ``marker_names``; see :func:`add_subject_markers`),
so the session's marker downloads hold the tracked markers and their error.

With a rig configuration (``rig serve --rig-config FILE``) live runs capture from its devices
(``Pipeline("hardware", rig_config=FILE)``; ``projector.transport: emulated`` and
``camera.device_class: BaslerCamEmu`` make a dry run without hardware). Tracking from real devices starts
from the first frame's landmarks when the service has them (``rig serve --landmarks LM.json``, the JSON of
DESIGN.md: iBUG number -> [x, y, z] mm); without them the tracking worker finds the face in the scans itself
(:mod:`tracker.registration.autoinit`), as it does in a replay of a recording without a simulated subject.
Record-only runs never start a tracking worker (``track=False``), on any rig.

What the adapter expects of ``rig.pipeline`` (the contract):

* ``Pipeline(source, *, n_sets, subject, clock, recording_path, results_path, landmarks, mode,
  realtime, seed, drain)``; ``source`` is ``"simulated"`` or a recording's path; ``start()`` and
  ``stop()`` return at once; ``wait(timeout)``; ``state`` in created, starting, running,
  stopping, finished, failed; ``add_listener(fn)`` called from its supervisor thread with
  ``Event(kind, data)``: ``preview`` (``set_index``, ``texture`` (h, w) uint8, ``points``
  (h', w', 3) float32 mm or None) and ``result`` (``set_index``, ``vertices`` (N, 3) or None,
  ``faces`` (F, 3) on the first, ``residual_rms_mm``, ``inlier_fraction``, ``latency_ms``);
* ``status()``: a :class:`rig.pipeline.PipelineStatus` (``status`` events carry its ``to_dict()``);
* the results file in the layout of :mod:`rig.pipeline.results` (``/vertices``, ``/faces``,
  ``/set_time``, ``/parameters`` + ``parameter_names``, ``/residual_rms_mm``, ...), and the
  recording's ``rig_settings`` attribute holding ``subject`` for a simulated subject.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np

from rig.sim.clock import ClockKind
from rig.pipeline.status import PipelineStatus
from rig.service.controller import ControllerError, Job, JobKind, LiveSink, RecordingUnreadable, RunStatus
from rig.service.errors import ServiceError
from rig.service.subject_markers import add_subject_markers, subject_of_recording

__all__ = ["PipelineController", "PipelineRun", "default_controller", "add_subject_markers", "load_landmarks_file"]

_ENDED = ("finished", "failed")


def _num(x) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def load_landmarks_file(path: str | Path) -> dict[int, list[float]]:
    """The first frame's landmarks from a JSON file: iBUG number (1..68, as a string) -> [x, y, z] mm.

    Raises
    ------
    ValueError
        A missing or unreadable file, or content that isn't such an object of at least 6 landmarks; the
        message names the file and the entry.
    """
    from tracker.landmarks_file import read_landmarks

    out = read_landmarks(path)
    if len(out) < 6:
        raise ValueError(f"landmarks {path}: expected at least 6 landmarks for the tracker's first fit, got {len(out)}")
    return out


class PipelineRun:
    """One run of the service on a :class:`rig.pipeline.Pipeline` (the Run protocol)."""

    def __init__(self, job: Job, sink: LiveSink, *, clock: ClockKind, subject: dict | None, seed: int,
                 n_sets: int | None, options: dict, rig_config: Path | None = None, simulated_rig: bool = True,
                 landmarks: dict | None = None):
        from rig.pipeline import Pipeline, PipelineError

        self.job = job
        self.sink = sink
        self._faces_sent = False
        self._restarts_seen = 0
        self._inlier_fraction: float | None = None
        self._finished = threading.Event()
        self._final: RunStatus | None = None
        self._note_error: str | None = None
        self._timer: threading.Timer | None = None
        self.subject = None
        if job.kind is JobKind.replay:
            source = str(job.source_recording)
            self.subject = subject_of_recording(job.source_recording)
            kwargs = dict(results_path=job.results_path, realtime=job.realtime)
        else:
            source = "simulated" if rig_config is None else "hardware"
            self.subject = dict(subject or {}) if simulated_rig else None
            kwargs = dict(n_sets=n_sets, subject=dict(subject or {}), clock=clock, seed=seed,
                          recording_path=job.recording_path, results_path=job.results_path,
                          drain=job.kind is JobKind.track, track=job.kind is JobKind.track)
            if rig_config is not None:
                kwargs["rig_config"] = rig_config
        # the controller's landmarks (rig serve --landmarks) are those of the person at the rig: live runs only
        given = job.landmarks if job.landmarks is not None or job.kind is JobKind.replay else landmarks
        # without landmarks: the simulated subject's truth where there is one, else the tracker finds the face
        has_subject = self.subject is not None if job.kind is JobKind.replay else simulated_rig
        landmarks = dict(given) if given is not None else "scene" if has_subject else "auto"
        try:
            sigma = job.landmark_sigma_mm if job.landmarks is not None else None
            self.pipeline = Pipeline(source, landmarks=landmarks, mode=job.mode, landmark_sigma_mm=sigma, **kwargs,
                                     **options)
        except (PipelineError, ValueError, TypeError) as exc:
            raise ControllerError(str(exc)) from exc
        # a live run's duration counts from its first captured frame (the heartbeat that reports it, ~0.5 s),
        # not from the request: starting the processes and opening the devices takes seconds
        self._duration_s = job.duration_s if job.kind is not JobKind.replay else None
        self._timer_lock = threading.Lock()
        self._stopping = False
        self.pipeline.add_listener(self._on_event)
        self.pipeline.start()
        self._closer = threading.Thread(target=self._close, name=f"run-{job.session}", daemon=True)
        self._closer.start()

    # ------------------------------------------------------------------ events (supervisor thread)

    def _start_timer(self) -> None:
        with self._timer_lock:
            if self._duration_s is None or self._timer is not None or self._stopping:
                return
            self._timer = threading.Timer(self._duration_s, self.pipeline.stop)
            self._timer.daemon = True
            self._timer.start()

    def _on_event(self, event) -> None:
        data = event.data
        if self._duration_s is not None and self._timer is None and (
                event.kind in ("preview", "result") or (event.kind == "status" and data.get("frames_captured"))):
            self._start_timer()
        if event.kind == "preview":
            index = int(data.get("set_index", -1))
            texture = data.get("texture")
            if texture is not None:
                self.sink.preview(index, np.asarray(texture))
            points = data.get("points")
            if points is not None and self.sink.wants("cloud"):
                self.sink.cloud(index, np.asarray(points).reshape(-1, 3))
        elif event.kind == "result":
            faces = data.get("faces")
            if faces is not None and not self._faces_sent:
                self.sink.topology(np.asarray(faces))
                self._faces_sent = True
            vertices = data.get("vertices")
            if not data.get("failed"):
                self._inlier_fraction = _num(data.get("inlier_fraction"))
            if vertices is not None and not data.get("failed"):
                self.sink.mesh(int(data.get("set_index", -1)), np.asarray(vertices),
                               _num(data.get("residual_rms_mm")), _num(data.get("inlier_fraction")),
                               _num(data.get("latency_ms")))
            elif data.get("failed"):
                self.sink.message(f"frame {data.get('set_index')}: not tracked ({data.get('message') or 'failed'})")
        elif event.kind == "status":
            restarts = int((data.get("worker") or {}).get("restarts", 0))
            if restarts > self._restarts_seen:
                self._restarts_seen = restarts
                self.sink.message(f"the tracking worker stopped answering and was restarted ({restarts} so far)")

    # ------------------------------------------------------------------ ending

    def _close(self) -> None:
        self.pipeline.wait()
        if self._timer is not None:
            self._timer.cancel()
        try:
            if self.pipeline.state == "finished" and self.job.results_path is not None and self.subject is not None \
                    and Path(self.job.results_path).is_file():
                n = add_subject_markers(self.job.results_path, self.subject)
                if n:
                    self.sink.message(f"skin markers of the simulated subject added to the results ({n} frames)")
        except (OSError, ValueError, KeyError) as exc:
            self._note_error = f"markers: {exc}"
            self.sink.message(f"could not add the subject's markers to the results: {exc}")
        self._final = self._map(self.pipeline.status(), running=False, inlier_fraction=self._inlier_fraction)
        self._finished.set()

    # ------------------------------------------------------------------ the Run protocol

    def stop(self) -> None:
        with self._timer_lock:
            self._stopping = True
            if self._timer is not None:
                self._timer.cancel()
        self.pipeline.stop()

    def wait(self, timeout_s: float | None = None) -> bool:
        return self._finished.wait(timeout_s)

    def done(self) -> bool:
        return self._finished.is_set()

    def status(self) -> RunStatus:
        if self._final is not None:
            return self._final
        return self._map(self.pipeline.status(), running=self.pipeline.state not in _ENDED,
                         inlier_fraction=self._inlier_fraction)

    @staticmethod
    def _map(s: PipelineStatus, running: bool, inlier_fraction: float | None = None) -> RunStatus:
        return RunStatus(
            running=running,
            elapsed_s=max(0.0, _num(s.elapsed_s) or 0.0),
            frames=s.frames_captured,
            recorded_frames=s.frames_recorded,
            scans=s.scans_sent or s.sets,
            tracked=s.results,
            fps=max(0.0, _num(s.fps_recent if running else s.fps) or 0.0),
            capture_fps=max(0.0, _num(s.decode_fps) or 0.0),
            dropped_frames=s.drops.capture_dropped,
            dropped_preview=s.drops.preview + s.drops.preview_queue,
            dropped_lossless=s.drops.lossless or 0,
            latency_p50_ms=_num(s.latency_ms.p50),
            latency_p99_ms=_num(s.latency_ms.p99),
            residual_rms_mm=_num(s.residual_rms_mm.last),
            inlier_fraction=inlier_fraction,
            worker_restarts=s.worker.restarts,
            error=s.error if s.state == "failed" else None,
        )


class PipelineController:
    """The Controller protocol over :class:`rig.pipeline.Pipeline` with the simulated rig.

    Parameters
    ----------
    clock : "realtime" (the projector's period: 120 camera frames/s, as the real rig) or
        "simulated" (as fast as rendering goes)
    subject : dict, the simulated subject's description (:class:`rig.pipeline.simulated.SimulatedSubject`;
        default a smile)
    seed : int, simulated sensor noise
    n_sets : int or None, live runs end after this many 3D frames (None: on stop or ``duration_s``)
    options : further keyword arguments of ``Pipeline`` (heartbeat_timeout_s, max_restarts, window, ...)
    """

    def __init__(self, clock: ClockKind | str = ClockKind.realtime, subject: dict | None = None, seed: int = 0,
                 n_sets: int | None = None, rig_config: str | Path | None = None,
                 landmarks: dict | None = None, **options):
        if clock not in tuple(ClockKind):
            raise ValueError(f"clock: expected 'realtime' or 'simulated', got {clock!r}")
        self.clock = ClockKind(clock)
        self.subject = dict(subject or {})
        self.seed = int(seed)
        self.n_sets = n_sets
        self.options = options
        self.landmarks = None if landmarks is None else {int(k): [float(c) for c in v] for k, v in landmarks.items()}
        self.rig_config = None if rig_config is None else Path(rig_config).resolve()
        self.simulated_rig = True
        if self.rig_config is None:
            self.description = f"pipeline (simulated rig, {clock} clock)"
        else:
            from rig.config import CameraBackend, ProjectorTransport, load_rig_config

            config = load_rig_config(self.rig_config)  # RigConfigError (a ValueError) naming the field
            self.simulated_rig = config.camera.backend is CameraBackend.simulated
            p, c = config.projector, config.camera
            projector = p.backend.value + (" (emulated)" if p.transport is ProjectorTransport.emulated else "")
            camera = c.backend.value + (f" ({c.device_class})" if c.device_class else "")
            self.description = f"pipeline (rig configuration {self.rig_config}: {projector} projector, {camera} camera)"
        self._runs: list[PipelineRun] = []
        self._lock = threading.Lock()

    def start(self, job: Job, sink: LiveSink) -> PipelineRun:
        if job.kind is JobKind.batch:  # the sessions' recordings on Dask, not the pipeline (rig.batch)
            from rig.service.batch_run import BatchRun

            run = BatchRun(job, sink)
            with self._lock:
                self._runs = [r for r in self._runs if not r.done()] + [run]
            return run
        run = PipelineRun(job, sink, clock=self.clock, subject=self.subject, seed=self.seed, n_sets=self.n_sets,
                          options=self.options, rig_config=self.rig_config, simulated_rig=self.simulated_rig,
                          landmarks=self.landmarks)
        with self._lock:
            self._runs = [r for r in self._runs if not r.done()] + [run]
        return run

    def check_recording(self, path: Path) -> None:
        """The recording opens as one (:meth:`rig.record.Recording.open`) and holds frames; else
        RecordingUnreadable naming the file and the reason."""
        from rig.record import Recording, RecordingError

        try:
            with Recording.open(path) as recording:
                n_frames = recording.n_frames
        except (RecordingError, OSError, ValueError, KeyError) as exc:
            raise RecordingUnreadable(str(exc)) from exc
        if n_frames == 0:
            raise RecordingUnreadable(f"recording {path}: holds no frame")

    def close(self) -> None:
        with self._lock:
            runs = list(self._runs)
        for run in runs:
            run.stop()
        deadline = time.monotonic() + 30
        for run in runs:
            run.wait(max(0.0, deadline - time.monotonic()))


def default_controller(rig_config: Path | None = None, clock: ClockKind | str = ClockKind.realtime,
                       landmarks: Path | None = None) -> PipelineController:
    """The controller ``rig serve`` uses: the pipeline on the simulated rig, or on the devices of ``rig_config``.

    Parameters
    ----------
    rig_config : path of a rig configuration (:mod:`rig.config`), or None for the simulated rig
    clock : "realtime" or "simulated", the simulated rig's pace (see :class:`PipelineController`)
    landmarks : path of the first frame's landmarks JSON, for tracking from the rig
    """
    try:
        from rig.pipeline import Pipeline  # noqa: F401 (the check that it imports)
    except ImportError as exc:
        raise ServiceError(f"the pipeline (rig.pipeline) can't be imported: {exc}") from exc
    lm = None
    if landmarks is not None:
        try:
            lm = load_landmarks_file(landmarks)
        except ValueError as exc:
            raise ServiceError(f"--landmarks: {exc}") from exc
    try:
        return PipelineController(clock=clock, rig_config=rig_config, landmarks=lm)
    except ValueError as exc:  # RigConfigError: the message names the file and the field
        raise ServiceError(f"--rig-config: {exc}") from exc
