"""The seam between the service and what drives the rig: the controller interface.

The service (:mod:`rig.service.app`) never touches devices, sockets or
processes itself. For every run it builds a :class:`Job` (what to do, where
the files go) and hands it to a :class:`Controller`, which starts the run in
the background and returns a :class:`Run` handle; the service polls
``Run.status()`` and calls ``Run.stop()``. Live data flows the other way
through the :class:`LiveSink` the service passes in: previews, point clouds
and tracked meshes, which the service throttles, encodes and pushes to the
browsers over Server-Sent Events.

Contract, for implementers:

* ``Controller.start(job, sink)`` returns at once (it may take a moment to
  spawn processes, never the length of the run) or raises
  :class:`ControllerError` with a message for the user (the service answers
  409 with it: device busy, recording unreadable, ...).
* ``Run.stop()`` asks the run to end and returns without waiting; ``Run.wait``
  waits for it. After the run ends, by itself (``job.duration_s`` elapsed,
  replay at its end) or on ``stop()``, ``Run.done()`` is true and
  ``Run.status()`` holds the final figures; ``status().error`` says why a
  failed run failed.
* The files: a live run with ``job.recording_path`` writes the raw recording
  there (the layout of :mod:`rig.record.recording`); ``job.results_path`` gets the tracked
  meshes in the results layout of :mod:`rig.service.results`. Write them
  under those names only (the session folder is the truth the service
  rebuilds its index from).
* ``LiveSink`` methods may be called from any thread, as often as the
  pipeline likes; they never block (they drop what the browsers can't take).
  ``sink.wants(kind)`` says whether a call would be used now, so a producer
  can skip the cost of making a preview nobody will see.
* ``Controller.check_recording(path)`` says, before a replay is started, whether the controller can
  play that recording: :class:`RecordingUnreadable` with the reason when not (the service answers 422
  and starts nothing, so no file is touched).
* ``Controller.close()`` stops every run and frees the devices (service shutdown).
"""

from __future__ import annotations

import enum
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Mapping, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "ControllerError",
    "RecordingUnreadable",
    "JobKind",
    "Job",
    "RunStatus",
    "LiveSink",
    "Run",
    "Controller",
    "NullSink",
]


class ControllerError(RuntimeError):
    """A run that can't start (device busy, unreadable recording, ...); the message is for the user."""


class RecordingUnreadable(ControllerError):
    """A recording the controller can't replay (not a recording, damaged, of another version); the message
    says why."""


class JobKind(str, enum.Enum):
    record = "record"  #: live capture, raw frames to ``recording_path``, no tracking
    track = "track"  #: live capture, decode, track into ``results_path`` (and record when ``recording_path``)
    replay = "replay"  #: ``source_recording`` through decode -> stream -> track into ``results_path``
    batch = "batch"  #: each (recording, results) pair of ``batch`` re-tracked on Dask (:mod:`rig.batch`)


@dataclass(frozen=True)
class Job:
    """One run, as the service asks for it.

    Attributes
    ----------
    session : str, the session's name
    kind : JobKind
    session_dir : Path, the session's folder (exists, writable)
    recording_path : Path or None, where a live run writes the raw recording (None: don't record)
    results_path : Path or None, where tracked meshes go (None for ``record``)
    source_recording : Path or None, the recording a ``replay`` plays
    duration_s : float or None, s, end the run by itself after this long (live runs)
    realtime : bool, replay paced at the recorded timestamps (else as fast as possible)
    mode : str, "set" (one 3D frame per phase-shift set) or "sliding" (one per camera frame)
    landmarks : mapping or None, iBUG number -> [x, y, z] mm of the first frame (None: the
        controller finds them; the simulated rig knows its subject's); the service gives a session's
        stored landmarks (``PUT /api/sessions/{name}/landmarks``) to its tracking and replay runs
    landmark_sigma_mm : float or None, mm, the ``landmarks``' error per axis as given with them (None: the
        tracker's default); the tracker weighs the landmarks by it
    batch : tuple of (recording, results) paths, a ``batch`` job's recordings and where each one's
        results go (written under a temporary name, renamed when complete)
    workers : int or None, a ``batch`` job's worker processes (None: one per core)
    overwrite : bool, a ``batch`` job re-tracks also the recordings whose results are up to date
    """

    session: str
    kind: JobKind
    session_dir: Path
    recording_path: Path | None = None
    results_path: Path | None = None
    source_recording: Path | None = None
    duration_s: float | None = None
    realtime: bool = False
    mode: str = "set"
    landmarks: Mapping[int, list[float]] | None = None
    landmark_sigma_mm: float | None = None
    batch: tuple[tuple[Path, Path], ...] = ()
    workers: int | None = None
    overwrite: bool = False


@dataclass(frozen=True)
class RunStatus:
    """A run's figures at one moment (the fields of :class:`rig.service.models.Status`).

    Attributes
    ----------
    running : bool
    elapsed_s : float, s since the run started
    frames : int, camera frames received
    recorded_frames : int, camera frames written to the recording
    scans : int, 3D frames decoded
    tracked : int, 3D frames tracked
    fps : float, tracked 3D frames per second (recent)
    capture_fps : float, decoded 3D frames per second (recent)
    dropped_frames : int, camera frames lost
    dropped_preview : int, preview messages dropped (lossy by design)
    dropped_lossless : int, scans lost on the tracking path (must stay 0)
    latency_p50_ms, latency_p99_ms : float or None, camera frame -> tracked mesh, ms
    residual_rms_mm : float or None, the last tracked frame's residual, mm RMS
    inlier_fraction : float or None
    worker_restarts : int
    batch_recordings, batch_done, batch_skipped, batch_failed : int, a batch's recordings: all, finished,
        skipped as up to date, failed
    error : str or None, why the run failed (None while it runs or when it ended well)
    """

    running: bool = False
    elapsed_s: float = 0.0
    frames: int = 0
    recorded_frames: int = 0
    scans: int = 0
    tracked: int = 0
    fps: float = 0.0
    capture_fps: float = 0.0
    dropped_frames: int = 0
    dropped_preview: int = 0
    dropped_lossless: int = 0
    latency_p50_ms: float | None = None
    latency_p99_ms: float | None = None
    residual_rms_mm: float | None = None
    inlier_fraction: float | None = None
    worker_restarts: int = 0
    batch_recordings: int = 0
    batch_done: int = 0
    batch_skipped: int = 0
    batch_failed: int = 0
    error: str | None = None

    def as_dict(self) -> dict:
        return asdict(self)


@runtime_checkable
class LiveSink(Protocol):
    """Where a run sends its live data (the service implements it; thread-safe, never blocks)."""

    def wants(self, kind: str) -> bool:
        """Whether a ``kind`` ("preview", "cloud", "mesh") sent now would be used (throttling hint)."""

    def preview(self, frame_index: int, texture: np.ndarray) -> None:
        """The fringe-free texture of a 3D frame: (H, W) uint8 or float (DN, 0-255)."""

    def cloud(self, frame_index: int, points: np.ndarray) -> None:
        """The decoded point cloud of a 3D frame: (N, 3) float, mm, camera frame (any subsample)."""

    def topology(self, faces: np.ndarray) -> None:
        """The tracked mesh's triangles, (F, 3) int, once per run (before the first ``mesh``)."""

    def mesh(self, frame_index: int, vertices: np.ndarray, residual_rms_mm: float, inlier_fraction: float,
             latency_ms: float | None) -> None:
        """A tracked mesh: (N, 3) float, mm, camera frame, and the tracker's figures for it."""

    def message(self, text: str) -> None:
        """A line for the people watching (worker restarted, frames dropped, ...)."""


@runtime_checkable
class Run(Protocol):
    """A run started by a :class:`Controller`."""

    def stop(self) -> None:
        """Ask the run to end; returns at once."""

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait until the run ended (files closed); True if it did within ``timeout_s``."""

    def done(self) -> bool:
        """The run ended (normally, on stop() or on an error)."""

    def status(self) -> RunStatus:
        """The run's figures now (the final ones once done)."""


@runtime_checkable
class Controller(Protocol):
    """What drives the rig for the service."""

    #: a few words for /api/health and the dashboard, e.g. "pipeline (simulated rig)"
    description: str

    def start(self, job: Job, sink: LiveSink) -> Run:
        """Start ``job`` in the background and return its handle; ControllerError if it can't start."""

    def check_recording(self, path: Path) -> None:
        """Raise RecordingUnreadable (saying why) when the recording at ``path`` can't be replayed."""

    def close(self) -> None:
        """Stop every run and free the devices."""


class NullSink:
    """A LiveSink that wants nothing (for runs nobody watches)."""

    def wants(self, kind: str) -> bool:
        return False

    def preview(self, frame_index: int, texture: np.ndarray) -> None:
        pass

    def cloud(self, frame_index: int, points: np.ndarray) -> None:
        pass

    def topology(self, faces: np.ndarray) -> None:
        pass

    def mesh(self, frame_index, vertices, residual_rms_mm, inlier_fraction, latency_ms) -> None:
        pass

    def message(self, text: str) -> None:
        pass
