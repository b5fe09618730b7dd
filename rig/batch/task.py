"""One recording re-tracked in one process: the body of a ``rig batch`` task.

:func:`track_recording` decodes and tracks a recording the way ``rig replay``
does, with the same pieces in the same order, in the calling process (a Dask
worker's one thread, or a notebook's): the recording's frames
(:func:`rig.record.replay.replay_frames`) into a :class:`rig.capture.SetAssembler`,
each set into a :class:`rig.decode.Decoder`, the first scan with a point cloud
and at least 6 landmarks on it initializing the tracker (the landmarks given,
or the recording's simulated subject's, as the decoder process takes them;
a recording of a real rig without landmarks given: the first scan with a point
cloud, and the tracker finds the face in it or in a later one),
every scan as a ``scan`` message (:class:`rig.stream.wire.Message`) into
:class:`tracker.worker.ScanTracker` (what the tracking worker process runs), and
each result into a :class:`rig.pipeline.results.ResultsWriter`. There is no
ZeroMQ and no subprocess in between, so the meshes are those of ``rig replay``
with nothing on the path that could change them (the scans are the same bytes:
the worker's ``scan_crc32`` column says so).

It takes paths and plain data only (a Dask task must never be handed an open
HDF5 file) and returns a :class:`RecordingSummary`. The results go to a
temporary name beside ``results`` (``.NAME.HOST-PID.partial``) and are renamed
to ``results`` once complete, so a task killed at any moment leaves no file
under the final name; the batch removes the partial files of killed attempts.

A recording that can't be read, decoded or tracked is not an exception here:
its summary carries the error (``status == "failed"``), so that a batch of
hundreds goes on.
"""

from __future__ import annotations

import functools
import json
import math
import os
import socket
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

__all__ = ["RecordingSummary", "track_recording", "partial_path", "SUMMARY_ATTR", "AUTO", "worker_name",
           "MIN_LANDMARKS", "PROGRESS_TOPIC"]

#: the results file's attribute holding the batch's summary of it (JSON of :class:`RecordingSummary`)
SUMMARY_ATTR = "batch_summary"
#: the ``landmarks`` that asks the tracker to find the face itself (:mod:`tracker.registration.autoinit`)
AUTO = "auto"
#: landmarks the first scan must have a point at for the tracker's first fit (as the decoder process asks)
MIN_LANDMARKS = 6
#: the Dask event topic a task reports its frames done on (``{"key": task key, "frames": n}``), about once a second
PROGRESS_TOPIC = "facetrack-batch-progress"
_DEFAULT_EXPOSURE_US = 8000.0  # the decoder process's default (rig.pipeline.source.SourceConfig.exposure_us)


@dataclass(frozen=True)
class RecordingSummary:
    """What a batch did with one recording (one row of ``summary.csv``, one object of ``summary.json``).

    Attributes
    ----------
    recording : str, the recording's path
    results : str, the results file's path (absent when failed)
    status : "tracked" (done now), "skipped" (its results were up to date) or "failed"
    frames : int, 3D frames (phase-shift sets) in the recording
    frames_tracked : int, 3D frames with a tracked mesh (rows of the results with ``failed`` False)
    frames_failed : int, ``frames - frames_tracked``: frames without a mesh (no point cloud, tracking lost,
        or before the first frame the tracker could start on)
    residual_rms_mm_median : float or None, mm, median over the tracked frames of the fine mesh's RMS
        distance to the scan
    seconds : float, s, wall time of the task (0 for a recording skipped)
    cpu_seconds : float, s, CPU time of the worker process during the task (what the task costs in core time,
        whatever else the machine ran meanwhile)
    decode_seconds, track_seconds : float, s, of ``seconds``: decoding the sets, tracking the scans (the
        rest is reading the recording, building the decoder and writing the results)
    decode_cpu_seconds, track_cpu_seconds : float, s, of ``cpu_seconds``: the same, in CPU time
    worker : str, the Dask worker that ran it (its address), or ``local:PID`` outside Dask
    error : str or None, why it failed
    """

    recording: str
    results: str
    status: str
    frames: int = 0
    frames_tracked: int = 0
    frames_failed: int = 0
    residual_rms_mm_median: float | None = None
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    decode_seconds: float = 0.0
    track_seconds: float = 0.0
    decode_cpu_seconds: float = 0.0
    track_cpu_seconds: float = 0.0
    worker: str = ""
    error: str | None = None

    def to_dict(self) -> dict:
        """The JSON object (``summary.json``'s entries)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping) -> "RecordingSummary":
        """Inverse of :meth:`to_dict` (unknown keys are ignored)."""
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


def worker_name() -> str:
    """The Dask worker running this task (its address), or ``local:PID`` outside a worker."""
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):  # not installed, or not inside a worker (ValueError: "No worker found")
        return f"local:{os.getpid()}"


class _Progress:
    """Reports a task's frames done to the scheduler's event log (inside a Dask worker), at most once a second."""

    def __init__(self, period_s: float = 1.0):
        try:
            from distributed import get_worker

            self._worker = get_worker()
            self._key = str(self._worker.get_current_task())
        except (ImportError, ValueError, KeyError):  # outside a worker (or its task): nobody to tell
            self._worker = None
        self.period_s = period_s
        self._last = time.monotonic()

    def __call__(self, frames: int) -> None:
        now = time.monotonic()
        if self._worker is not None and now - self._last >= self.period_s:
            self._last = now
            self._worker.log_event(PROGRESS_TOPIC, {"key": self._key, "frames": int(frames)})


def partial_path(results: str | os.PathLike, host: str | None = None, pid: int | None = None) -> Path:
    """Where a task writes ``results`` until it is complete: ``.NAME.HOST-PID.partial`` beside it."""
    results = Path(results)
    host = socket.gethostname() if host is None else host
    pid = os.getpid() if pid is None else pid
    return results.with_name(f".{results.name}.{host}-{pid}.partial")


def _one_thread() -> None:
    """OpenCV's thread pool to one thread (the BLAS ones are set through the environment, before they load)."""
    import cv2

    cv2.setNumThreads(1)


@functools.lru_cache(maxsize=2)
def _decoder(calibration_yaml: str, spec_json: str):
    """A decoder of this calibration and pattern specification, kept for the worker's next recordings.

    Building one takes seconds (the depth curves of every pixel), as long as tracking a few dozen sets;
    the recordings of a lab's archive mostly share their rig, so a worker builds it once. One thread per
    worker runs the tasks, so a decoder is never used by two at once.
    """
    from rig.decode import Decoder
    from rig.patterns import PatternSpec
    from rig.record import calibration_from_text

    return Decoder(calibration_from_text(calibration_yaml), PatternSpec.model_validate_json(spec_json))


def _decoder_for(recording, calibration):
    """The decoder of a recording: its own calibration, or the file ``calibration``."""
    from rig.calibration import load_calibration
    from rig.record import calibration_text

    cal = recording.calibration if calibration is None else load_calibration(calibration)
    return _decoder(calibration_text(cal), recording.spec.model_dump_json())


def _landmarks_source(landmarks, settings: dict):
    """The first frame's landmarks given (a mapping), or the recording's simulated subject (whose truth gives them),
    or neither ("auto", or a recording of a real rig): the tracker finds the face itself
    (:mod:`tracker.registration.autoinit`)."""
    if isinstance(landmarks, str) and landmarks == AUTO:
        return None, None
    if landmarks is not None:
        if not isinstance(landmarks, Mapping):
            raise TypeError(f"landmarks: expected a mapping iBUG number -> [x, y, z] mm, 'auto' or None, got "
                            f"{type(landmarks).__name__}")
        return {int(k): [float(c) for c in v] for k, v in landmarks.items()}, None
    subject = settings.get("subject")
    if not isinstance(subject, dict) or settings.get("source", "simulated") != "simulated":
        return None, None
    from rig.pipeline.simulated import SimulatedSubject

    return None, SimulatedSubject(subject)


class _Tally:
    """The counts and times of one recording's task."""

    def __init__(self):
        self.frames = 0
        self.skipped_before_init = 0
        self.no_cloud = 0
        self.tracked = 0
        self.residuals: list[float] = []
        self.decode_s = self.decode_cpu = 0.0
        self.track_s = self.track_cpu = 0.0
        self.first_warning = ""


def _track_sets(recording, decoder, tracker, writer, landmarks, subject, tally: _Tally, progress) -> None:
    """Every set of the recording: decode, (first) landmarks, track, write (the decoder process's ``handle``
    and the worker's ``result``, without the stream between them)."""
    from rig.capture import SetAssembler
    from rig.record.replay import replay_frames
    from rig.stream.wire import Message

    settings = recording.settings
    exposure_s = float(settings.get("camera_settings", {}).get("exposure_us", _DEFAULT_EXPOSURE_US)) * 1e-6
    assembler = SetAssembler(recording.spec.n_patterns, recording.spec.shifts)  # one 3D frame per set, as rig replay
    initialized = False

    def handle(ps, host_time: float) -> None:
        nonlocal initialized
        tally.frames += 1
        t0, c0 = time.perf_counter(), time.process_time()
        scan = decoder.decode(ps.images)
        t1 = time.perf_counter()
        tally.decode_s += t1 - t0
        tally.decode_cpu += time.process_time() - c0
        if not scan.status.ok:
            tally.no_cloud += 1
            tally.first_warning = tally.first_warning or "; ".join(scan.status.warnings)
        set_time = float(np.mean(ps.timestamps)) + exposure_s / 2
        meta = {"set_index": int(ps.index), "set_time": set_time, "host_time": host_time,
                "trigger_indices": [int(i) for i in ps.trigger_indices],
                "timestamps": [float(t) for t in ps.timestamps], "ok": bool(scan.status.ok),
                "n_points": int(scan.status.n_points), "decode_ms": 1e3 * (t1 - t0)}
        if not initialized:
            auto = landmarks is None and subject is None  # no landmarks: the tracker finds the face
            lm = landmarks
            if lm is None and subject is not None and scan.status.ok:
                lm = subject.landmarks_on_scan(set_time, scan.xyz)
            if not scan.status.ok or not (auto or (lm and len(lm) >= MIN_LANDMARKS)):
                tally.skipped_before_init += 1
                return
            if lm:
                meta["landmarks"] = {str(k): [float(c) for c in v] for k, v in lm.items()}
            initialized = True
        message = Message(kind="scan", seq=tally.frames - 1, time=time.time(), meta=meta,
                          arrays={"xyz": scan.xyz, "texture": scan.texture, "quality": scan.quality})
        t2, c2 = time.perf_counter(), time.process_time()
        result_meta, arrays = tracker.result(message)
        tally.track_s += time.perf_counter() - t2
        tally.track_cpu += time.process_time() - c2
        writer.write(result_meta, arrays, 1e3 * (time.time() - host_time))
        rms = result_meta.get("residual_rms_mm")
        if not result_meta.get("failed"):
            tally.tracked += 1
            if rms is not None and math.isfinite(rms):
                tally.residuals.append(float(rms))

    host_time = time.time()
    for frame in replay_frames(recording):
        host_time = time.time()
        for ps in assembler.push(frame):
            handle(ps, host_time)
            progress(tally.frames)
    for ps in assembler.finish():
        handle(ps, host_time)


def _no_start_error(tally: _Tally, landmarks_given: bool) -> str:
    """Why the tracker never started on a recording."""
    if tally.frames == 0:
        return "the recording holds no complete phase-shift set"
    if tally.no_cloud == tally.frames:
        return (f"decoding failed: none of its {tally.frames} sets decoded to a point cloud"
                + (f" ({tally.first_warning})" if tally.first_warning else ""))
    where = "the landmarks given" if landmarks_given else "the simulated subject's landmarks"
    return (f"the tracker could not start: no set had a point cloud with at least {MIN_LANDMARKS} of {where} "
            f"on it ({tally.frames} sets, {tally.no_cloud} without a point cloud)")


def track_recording(recording: str | os.PathLike, results: str | os.PathLike, *,
                    calibration: str | os.PathLike | None = None,
                    landmarks: Mapping | str | None = None) -> RecordingSummary:
    """Decode and track one recording into a results file, as ``rig replay`` would; never raises for the
    recording's faults (they are the summary's ``error``).

    Parameters
    ----------
    recording : path of a recording (:mod:`rig.record.recording` layout)
    results : path of the results file to write (:mod:`rig.pipeline.results` layout); its folder must exist.
        Replaced only when this run completes.
    calibration : path of a calibration file (OpenCV FileStorage YAML) to decode with instead of the
        recording's own (a corrected calibration), or None
    landmarks : mapping iBUG-68 number -> [x, y, z] mm of the first tracked frame, "auto" (the tracker finds
        the face), or None for the recording's simulated subject (a recording of the simulated rig carries it;
        a real rig's is tracked as with "auto")

    Returns
    -------
    RecordingSummary, ``status`` "tracked" or "failed" (with ``error``)
    """
    t_start, cpu_start = time.perf_counter(), time.process_time()
    recording, results = Path(recording), Path(results)
    worker = worker_name()
    tally = _Tally()
    partial = partial_path(results)
    try:
        summary = _run(recording, results, partial, calibration, landmarks, tally, worker, (t_start, cpu_start))
    except Exception as exc:  # the recording's failure, whatever it is, is its summary's; the batch goes on
        partial.unlink(missing_ok=True)
        summary = RecordingSummary(
            recording=str(recording), results=str(results), status="failed", frames=tally.frames,
            frames_tracked=0, frames_failed=tally.frames, seconds=time.perf_counter() - t_start,
            cpu_seconds=time.process_time() - cpu_start, decode_seconds=tally.decode_s, track_seconds=tally.track_s,
            decode_cpu_seconds=tally.decode_cpu, track_cpu_seconds=tally.track_cpu, worker=worker,
            error=f"{type(exc).__name__}: {exc}")
    return summary


def _run(recording: Path, results: Path, partial: Path, calibration, landmarks, tally: _Tally, worker: str,
         started: tuple[float, float]) -> RecordingSummary:
    from rig.pipeline.results import ResultsWriter
    from rig.record import Recording
    from tracker.worker import ScanTracker

    _one_thread()
    if not results.parent.is_dir():
        raise FileNotFoundError(f"results {results}: the folder {results.parent} does not exist")
    with Recording.open(recording) as rec:
        rec.require_whole()  # a truncated copy would decode its missing frames as zeros
        given, subject = _landmarks_source(landmarks, rec.settings)
        # what the results were made with: a later batch re-tracks them when asked for another calibration
        # or other landmarks (rig.batch.plan.up_to_date)
        session = {"source": "batch", "recording": str(recording.resolve()),
                   "calibration": None if calibration is None else str(Path(calibration).resolve()),
                   "landmarks_given": landmarks if landmarks == AUTO else
                   None if given is None else {str(k): v for k, v in given.items()}}
        decoder = _decoder_for(rec, calibration)
        tracker = ScanTracker(0, 0.0, None, {"received": 0, "tracked": 0, "failed": 0})
        writer = ResultsWriter(partial, session=session)
        try:
            _track_sets(rec, decoder, tracker, writer, given, subject, tally, _Progress())
        finally:
            writer.close()
    if tally.frames == tally.skipped_before_init:
        raise RuntimeError(_no_start_error(tally, given is not None))
    summary = RecordingSummary(
        recording=str(recording), results=str(results), status="tracked", frames=tally.frames,
        frames_tracked=tally.tracked, frames_failed=tally.frames - tally.tracked,
        residual_rms_mm_median=float(np.median(tally.residuals)) if tally.residuals else None,
        seconds=time.perf_counter() - started[0], cpu_seconds=time.process_time() - started[1],
        decode_seconds=tally.decode_s, track_seconds=tally.track_s, decode_cpu_seconds=tally.decode_cpu,
        track_cpu_seconds=tally.track_cpu, worker=worker)
    _stamp(partial, summary)
    os.replace(partial, results)
    return summary


def _stamp(path: Path, summary: RecordingSummary) -> None:
    """Keep the summary in the (closed, complete) results file, for the batches that find it up to date."""
    import h5py

    with h5py.File(path, "a") as f:
        f.attrs[SUMMARY_ATTR] = json.dumps(summary.to_dict())
