"""The pipeline's live figures: :class:`PipelineStatus`, what :meth:`rig.pipeline.Pipeline.status` returns.

A frozen dataclass (with small ones for the latency, residual, drop and worker figures); its
:meth:`~PipelineStatus.to_dict` is the JSON form that the ``status`` events, the demo's report and
the benchmark carry (the same keys as the fields).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from rig.pipeline.modes import SourceMode

__all__ = ["PipelineStatus", "LatencyFigures", "ResidualFigures", "DropFigures", "WorkerFigures", "STATES"]

#: the states of a pipeline, in the order they come (it ends finished or failed)
STATES = ("created", "starting", "running", "stopping", "finished", "failed")


@dataclass(frozen=True)
class LatencyFigures:
    """Latency from a set's capture (host time) to its tracked result, ms; None before the first result."""

    p50: float | None = None
    p99: float | None = None
    last: float | None = None


@dataclass(frozen=True)
class ResidualFigures:
    """The tracker's residual RMS of the tracked (not failed) frames, mm; None before the first."""

    last: float | None = None
    median: float | None = None


@dataclass(frozen=True)
class DropFigures:
    """What was lost or left on the way, counted where it happened.

    Attributes
    ----------
    capture_dropped, duplicated, out_of_order, incomplete_sets : the set assembler's counts of camera frames
    lossless : scans sent and not tracked, once the session has finished (None before)
    abandoned : scans left undecoded or unsent at a stop without drain
    skipped_before_init : scans before the first one the tracker could be initialized on
    preview : previews dropped by the lossy channel; preview_queue : events dropped by full subscriptions
    malformed : messages dropped as malformed on any channel
    duplicate_results : results that came twice (a restarted worker re-tracked a scan)
    """

    capture_dropped: int = 0
    duplicated: int = 0
    out_of_order: int = 0
    incomplete_sets: int = 0
    lossless: int | None = None
    abandoned: int = 0
    skipped_before_init: int = 0
    preview: int = 0
    preview_queue: int = 0
    malformed: int = 0
    duplicate_results: int = 0


@dataclass(frozen=True)
class WorkerFigures:
    """The tracking worker: its process id (None when none runs), restarts, every pid so far, its last heartbeat's stats."""

    pid: int | None = None
    restarts: int = 0
    pids: tuple[int, ...] = ()
    stats: dict = field(default_factory=dict)


@dataclass(frozen=True)
class PipelineStatus:
    """The session's live figures.

    Attributes
    ----------
    state : one of :data:`STATES`; error : why it failed (None otherwise)
    source : SourceMode
    elapsed_s : s since :meth:`~rig.pipeline.Pipeline.start` (to the end, once ended)
    frames_captured, frames_recorded : camera frames read and written to the recording
    sets : phase-shift sets assembled; scans_sent : scans streamed to the worker
    untracked_sets : sets of a record-only session (``tracking`` False)
    results : sets with a result; failed_frames : results flagged failed
    decode_failed : sets the decoder gave no valid scan for
    fps : results per second over the session; fps_recent : over the last 2 s
    capture_fps, decode_fps : camera frames and decoded sets per second over the capture
    decode_ms_mean : ms per decoded set (None before the first)
    latency_ms : LatencyFigures; residual_rms_mm : ResidualFigures; drops : DropFigures
    scan_mb : MB of scans streamed; backlog : frames waiting for the decoder
    unacked : scans sent and not acked; resent : scans sent again (to a restarted worker)
    worker : WorkerFigures
    recording_path, results_path : str or None
    hardware : the hardware source's device figures after the capture
        (:meth:`rig.pipeline.hardware.HardwareRig.report`), else None
    """

    state: str
    error: str | None
    source: SourceMode
    elapsed_s: float = 0.0
    frames_captured: int = 0
    frames_recorded: int = 0
    sets: int = 0
    scans_sent: int = 0
    untracked_sets: int = 0
    tracking: bool = True
    results: int = 0
    failed_frames: int = 0
    decode_failed: int = 0
    fps: float = 0.0
    fps_recent: float = 0.0
    capture_fps: float = 0.0
    decode_fps: float = 0.0
    decode_ms_mean: float | None = None
    latency_ms: LatencyFigures = LatencyFigures()
    residual_rms_mm: ResidualFigures = ResidualFigures()
    drops: DropFigures = DropFigures()
    scan_mb: float = 0.0
    backlog: int = 0
    unacked: int = 0
    resent: int = 0
    worker: WorkerFigures = WorkerFigures()
    recording_path: str | None = None
    results_path: str | None = None
    hardware: dict | None = None

    def to_dict(self) -> dict:
        """The JSON form: the fields as plain values (nested figures as dicts, the source as its string)."""
        d = asdict(self)
        d["source"] = self.source.value
        d["worker"]["pids"] = list(self.worker.pids)
        return d
