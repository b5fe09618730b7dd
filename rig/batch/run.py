"""Running a planned batch on Dask distributed: one task per recording, the summary, the progress.

Without a client, :func:`run_batch` starts a :class:`distributed.LocalCluster` of
one worker process per core, one thread each (:func:`local_cluster`), and closes
it at the end; with ``scheduler`` it connects to a running scheduler (``dask
scheduler`` / ``dask worker`` on workstations, dask-jobqueue on SLURM: see
``deploy/batch/``); with ``client`` it uses a notebook's own. What crosses to the
workers is the task function (:func:`rig.batch.task.track_recording`, found by
its module's name: the numba kernels it calls load from their cache on each
worker, nothing compiled is serialised) and paths; what comes back is a
:class:`~rig.batch.task.RecordingSummary` per recording.

Failures stay contained: a recording that can't be read, decoded or tracked
comes back as a failed summary; a worker that dies in a task (killed, out of
memory) gets the task rescheduled on another worker by the scheduler (up to
``distributed.scheduler.allowed-failures`` deaths, 3 by default, after which it
is failed with the reason). The partial results of a killed attempt are removed
once the recording's task has ended.
"""

from __future__ import annotations

import csv
import io
import json
import os
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

from rig.batch.plan import BatchError, BatchItem, BatchPlan
from rig.batch.task import PROGRESS_TOPIC, RecordingSummary, track_recording

__all__ = ["BatchProgress", "BatchReport", "THREAD_ENV", "local_cluster", "submit", "run_batch", "write_summary",
           "remove_partials", "require_distributed", "INSTALL_HINT"]

#: The thread pools of a worker process, each to one thread: a worker is one core, and Dask runs one task per
#: thread (BLAS / OpenMP read these when they load, so they are set in the worker's environment at its start).
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "NUMEXPR_NUM_THREADS": "1", "VECLIB_MAXIMUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}

INSTALL_HINT = "pip install 'facetrack[batch]' (dask[distributed])"


def require_distributed():
    """The ``distributed`` module; BatchError saying what to install when it isn't."""
    try:
        import distributed
    except ImportError as exc:
        raise BatchError(f"rig batch runs on Dask distributed, which is not installed: {INSTALL_HINT}") from exc
    return distributed


@dataclass(frozen=True)
class BatchProgress:
    """Where a running batch stands (given to the ``progress`` callback of :func:`run_batch`).

    Attributes
    ----------
    total : int, recordings of the batch (up-to-date ones included)
    done : int, recordings finished (tracked, skipped or failed)
    skipped, failed : int
    frames : int, 3D frames done in this run: the recordings tracked, and those of the running tasks
    frames_tracked : int, 3D frames with a tracked mesh, of the recordings tracked
    elapsed_s : float, s since the tasks were submitted
    frames_per_second : float, ``frames / elapsed_s``
    eta_s : float or None, s, time left at the rate so far (None before the first recording is done)
    """

    total: int
    done: int
    skipped: int
    failed: int
    frames: int
    frames_tracked: int
    elapsed_s: float
    frames_per_second: float
    eta_s: float | None


@dataclass(frozen=True)
class BatchReport:
    """The outcome of :func:`run_batch`.

    Attributes
    ----------
    summaries : one per recording, in the order given
    seconds : float, s, wall time from submitting the first task to the last result
    n_workers : int, workers of the cluster at the start
    dashboard : str or None, the Dask dashboard's address
    summary_json, summary_csv : Path, the summary files written
    stopped : bool, the batch was stopped before its end (the recordings not done are failed "cancelled")
    """

    summaries: tuple[RecordingSummary, ...]
    seconds: float
    n_workers: int
    dashboard: str | None
    summary_json: Path
    summary_csv: Path
    stopped: bool = False

    def count(self, status: str) -> int:
        return sum(s.status == status for s in self.summaries)

    @property
    def ok(self) -> bool:
        """No recording failed."""
        return self.count("failed") == 0

    @property
    def frames_tracked_now(self) -> int:
        """3D frames of the recordings tracked in this run (not the skipped ones)."""
        return sum(s.frames for s in self.summaries if s.status == "tracked")

    @property
    def frames_per_second(self) -> float:
        return self.frames_tracked_now / self.seconds if self.seconds > 0 else 0.0


def local_cluster(n_workers: int | None = None, *, dashboard_address: str | None = ":8787", **kwargs):
    """A LocalCluster of ``n_workers`` processes (default: one per core), one thread each, thread pools at one.

    Parameters
    ----------
    n_workers : int >= 1 or None (``os.cpu_count()``; the CPUs this process may use, where it can tell)
    dashboard_address : the dashboard's address (":8787"; ":0" any free port; None: no dashboard)
    kwargs : further arguments of :class:`distributed.LocalCluster`
    """
    distributed = require_distributed()
    if n_workers is None:
        n_workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if not isinstance(n_workers, int) or n_workers < 1:
        raise BatchError(f"workers: expected an integer >= 1, got {n_workers!r}")
    env = {**THREAD_ENV, **kwargs.pop("env", {})}
    return distributed.LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                                    dashboard_address=dashboard_address, env=env, **kwargs)


def submit(client, plan: BatchPlan) -> list:
    """Submit one task per recording of ``plan.to_run`` to ``client``; the futures, in ``plan.to_run``'s order.

    Each future's result is a :class:`~rig.batch.task.RecordingSummary` (``client.gather(futures)``); a
    recording's own faults are in it, not raised. The tasks' keys name the recordings (the dashboard shows
    them), larger recordings get a higher priority (the longest tasks start first).
    """
    batch = uuid.uuid4().hex[:8]
    futures = []
    n = len(plan.to_run)
    for k, item in enumerate(plan.to_run):
        futures.append(client.submit(
            track_recording, str(item.recording), str(item.results),
            calibration=None if plan.calibration is None else str(plan.calibration),
            landmarks=plan.landmarks, key=f"track-{Path(item.recording).stem}-{batch}-{k}", pure=False,
            priority=n - k))
    return futures


def remove_partials(results: str | os.PathLike) -> int:
    """Remove the partial files that attempts at ``results`` left (killed tasks); returns how many."""
    results = Path(results)
    n = 0
    for p in results.parent.glob(f".{results.name}.*.partial"):
        try:
            p.unlink()
            n += 1
        except FileNotFoundError:
            pass
    return n


def _failed(item: BatchItem, error: str) -> RecordingSummary:
    return RecordingSummary(recording=str(item.recording), results=str(item.results), status="failed",
                            error=error)


def _outcome(item: BatchItem, future) -> RecordingSummary:
    """The summary a finished future gives (a task's exception or a cancellation is the recording's error)."""
    status = future.status
    if status == "finished":
        return future.result()
    if status == "cancelled":
        return _failed(item, "cancelled: the scheduler dropped the task (restarted, or cancelled by another client)")
    exc = future.exception()
    return _failed(item, f"{type(exc).__name__}: {exc}")


def _running_frames(client, pending: dict) -> int:
    """3D frames the running tasks have done, from their latest reports (:data:`rig.batch.task.PROGRESS_TOPIC`)."""
    try:
        events = client.get_events(PROGRESS_TOPIC)
    except (OSError, TimeoutError):  # the scheduler is slow to answer: progress is not worth waiting for
        return 0
    latest: dict[str, int] = {}
    for _, msg in events:
        latest[str(msg.get("key"))] = int(msg.get("frames", 0))
    return sum(latest.get(str(f.key), 0) for f in pending.values())


def _progress(plan: BatchPlan, done: dict, t0: float, running_frames: int = 0) -> BatchProgress:
    summaries = list(done.values())
    frames = sum(s.frames for s in summaries if s.status == "tracked") + running_frames
    elapsed = time.perf_counter() - t0
    n_done = len(summaries) + len(plan.up_to_date)
    left = plan.n_recordings - n_done
    eta = None if not summaries else elapsed / len(summaries) * left
    return BatchProgress(total=plan.n_recordings, done=n_done, skipped=len(plan.up_to_date),
                         failed=sum(s.status == "failed" for s in summaries), frames=frames,
                         frames_tracked=sum(s.frames_tracked for s in summaries if s.status == "tracked"),
                         elapsed_s=elapsed,
                         frames_per_second=frames / elapsed if elapsed > 0 else 0.0, eta_s=eta)


def _connect(client, scheduler: str | None, workers: int | None, dashboard_address: str | None):
    """The client to run on, and the cluster this call started (None when it uses another's)."""
    distributed = require_distributed()
    if client is not None:
        return client, None
    if scheduler is not None:
        try:
            return distributed.Client(scheduler, timeout="30s"), None
        except (OSError, TimeoutError) as exc:
            raise BatchError(f"--scheduler {scheduler}: can't connect ({exc})") from exc
    cluster = local_cluster(workers, dashboard_address=dashboard_address)
    return distributed.Client(cluster), cluster


def run_batch(plan: BatchPlan, *, client=None, scheduler: str | None = None, workers: int | None = None,
              progress: Callable[[BatchProgress], None] | None = None, stop: threading.Event | None = None,
              on_start: Callable[[str | None, int], None] | None = None, dashboard_address: str | None = ":8787",
              poll_s: float = 0.5) -> BatchReport:
    """Track every recording of ``plan.to_run`` on Dask; write ``summary.json`` and ``summary.csv``.

    Parameters
    ----------
    plan : from :func:`rig.batch.plan.plan_batch` or :func:`rig.batch.plan.plan_items`
    client : a ``distributed.Client`` to run on (a notebook's); it stays open
    scheduler : address of a running scheduler (``tcp://host:8786``), when no client is given
    workers : without client and scheduler, the LocalCluster's worker processes (default: one per core)
    progress : called every ``poll_s`` and at each recording's end with a :class:`BatchProgress`
    stop : set it to stop the batch: every recording not done is cancelled (failed "cancelled"; a local
        cluster of this call is closed, its running tasks with it, and their partial files stay until the
        next batch of those recordings)
    on_start : called once connected with the dashboard's address (or None) and the number of workers
    dashboard_address : the LocalCluster's dashboard (None: none)

    Returns
    -------
    BatchReport (``ok`` False when any recording failed)
    """
    if not plan.to_run:  # everything up to date: no cluster to start
        return _report(plan, {}, 0.0, 0, None, False)
    client, cluster = _connect(client, scheduler, workers, dashboard_address)
    try:
        n_workers = len(client.scheduler_info().get("workers", {}))
        dashboard = getattr(client, "dashboard_link", None)
        if on_start is not None:
            on_start(dashboard, n_workers)
        t0 = time.perf_counter()
        futures = submit(client, plan)
        done: dict[int, RecordingSummary] = {}
        stopped = False
        pending = dict(enumerate(futures))
        while pending:
            if stop is not None and stop.is_set():
                stopped = True
                client.cancel(list(pending.values()))
                for k in pending:
                    done[k] = _failed(plan.to_run[k], "cancelled: the batch was stopped before this recording "
                                      "was done")
                break
            for k, f in list(pending.items()):
                if f.done():
                    done[k] = _outcome(plan.to_run[k], f)
                    pending.pop(k)
                    remove_partials(plan.to_run[k].results)
            if progress is not None:
                progress(_progress(plan, done, t0, _running_frames(client, pending) if pending else 0))
            if pending:
                time.sleep(poll_s)
        seconds = time.perf_counter() - t0
    finally:
        if cluster is not None:
            client.close()
            cluster.close()
    return _report(plan, done, seconds, n_workers, dashboard, stopped)


def _report(plan: BatchPlan, done: dict, seconds: float, n_workers: int, dashboard, stopped: bool) -> BatchReport:
    """The summaries in the order the recordings were given, written to the summary files."""
    by_recording = {str(s.recording): s for s in (*plan.up_to_date, *done.values())}
    summaries = tuple(by_recording[str(r)] for r in plan.order if str(r) in by_recording)
    json_path, csv_path = write_summary(plan.summary_dir, summaries)
    return BatchReport(summaries, seconds, n_workers, dashboard, json_path, csv_path, stopped)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def write_summary(folder: str | os.PathLike, summaries: Sequence[RecordingSummary]) -> tuple[Path, Path]:
    """``summary.json`` (a list of objects, one per recording) and ``summary.csv`` (the same columns) in ``folder``."""
    folder = Path(folder)
    rows = [s.to_dict() for s in summaries]
    json_path, csv_path = folder / "summary.json", folder / "summary.csv"
    _write_atomic(json_path, json.dumps(rows, indent=2) + "\n")
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=[f.name for f in fields(RecordingSummary)], lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if v is None else v for k, v in row.items()})
    _write_atomic(csv_path, buf.getvalue())
    return json_path, csv_path
