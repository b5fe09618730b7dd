"""A service run that re-tracks a set of sessions' recordings as one batch (:mod:`rig.batch`, on Dask).

:class:`BatchRun` is the :class:`~rig.service.controller.Run` of a ``batch`` job: in a thread of its own
it plans the job's (recording, results) pairs (:func:`rig.batch.plan_items`: up-to-date results are
skipped unless ``job.overwrite``), runs them on a LocalCluster of ``job.workers`` processes
(:func:`rig.batch.run_batch`), and reports the progress as its status (``batch_*``, ``tracked``, ``fps``).
The summary files go to ``<session>/batch/``. As after a replay, the results of a recording of the
simulated subject get its skin markers (:func:`rig.service.subject_markers.add_subject_markers`), so
the sessions' marker downloads work. A batch in which any recording failed ends with an error that names
how many and the first reason (the session is then ``failed``, as ``rig batch`` exits 1).
"""

from __future__ import annotations

import threading
import time

from rig.service.controller import ControllerError, Job, LiveSink, RunStatus

__all__ = ["BatchRun", "BATCH_FOLDER"]

BATCH_FOLDER = "batch"


class BatchRun:
    """The Run of a ``batch`` job (see the module docstring)."""

    def __init__(self, job: Job, sink: LiveSink, dashboard_address: str | None = ":0"):
        from rig.batch import BatchError, BatchItem, plan_items
        from rig.batch.run import require_distributed

        try:
            require_distributed()
            self.plan = plan_items([BatchItem(rec, res) for rec, res in job.batch], job.session_dir / BATCH_FOLDER,
                                   force=job.overwrite)
        except BatchError as exc:
            raise ControllerError(str(exc)) from exc
        self.job, self.sink = job, sink
        self.dashboard_address = dashboard_address
        self._stop = threading.Event()
        self._finished = threading.Event()
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._progress = None
        self._final: RunStatus | None = None
        self._thread = threading.Thread(target=self._run, name=f"batch-{job.session}", daemon=True)
        self._thread.start()

    def _on_start(self, dashboard, n_workers: int) -> None:
        self.sink.message(f"batch: {self.plan.n_recordings} recordings ({len(self.plan.up_to_date)} up to date) on "
                          f"{n_workers} Dask workers; dashboard {dashboard or 'none'}")

    def _on_progress(self, progress) -> None:
        with self._lock:
            self._progress = progress

    def _run(self) -> None:
        from rig.batch import run_batch

        error = None
        report = None
        try:
            report = run_batch(self.plan, workers=self.job.workers, progress=self._on_progress, stop=self._stop,
                               on_start=self._on_start, dashboard_address=self.dashboard_address)
            self._add_markers(report)
            failed = [s for s in report.summaries if s.status == "failed"]
            if failed:
                error = (f"{len(failed)} of {len(report.summaries)} recordings failed (see "
                         f"{BATCH_FOLDER}/summary.json); {failed[0].recording}: {failed[0].error}")
        except Exception as exc:  # the batch's failure is the run's error (the session's), not the thread's end
            error = f"{type(exc).__name__}: {exc}"
        with self._lock:
            self._final = self._status(running=False, report=report, error=error)
        self._finished.set()

    def _add_markers(self, report) -> None:
        """The simulated subject's skin markers into the results of the recordings tracked now."""
        from pathlib import Path

        from rig.service.subject_markers import add_subject_markers, subject_of_recording

        for s in report.summaries:
            subject = subject_of_recording(Path(s.recording)) if s.status == "tracked" else None
            if subject is not None:
                try:
                    add_subject_markers(s.results, subject)
                except (OSError, ValueError, KeyError) as exc:
                    self.sink.message(f"could not add the subject's markers to {s.results}: {exc}")

    def _status(self, running: bool, report=None, error: str | None = None) -> RunStatus:
        p = self._progress
        total = self.plan.n_recordings
        if report is not None:
            done, skipped = len(report.summaries), report.count("skipped")
            failed = report.count("failed")
            tracked = sum(s.frames_tracked for s in report.summaries if s.status == "tracked")
            scans = report.frames_tracked_now
            fps = report.frames_per_second
        else:
            done = p.done if p else len(self.plan.up_to_date)
            skipped, failed = len(self.plan.up_to_date), (p.failed if p else 0)
            scans, tracked = (p.frames, p.frames_tracked) if p else (0, 0)
            fps = p.frames_per_second if p else 0.0
        return RunStatus(running=running, elapsed_s=time.monotonic() - self._t0, scans=scans, tracked=tracked,
                         fps=fps, batch_recordings=total, batch_done=done, batch_skipped=skipped,
                         batch_failed=failed, error=error)

    # ------------------------------------------------------------------ the Run protocol

    def stop(self) -> None:
        self._stop.set()

    def wait(self, timeout_s: float | None = None) -> bool:
        return self._finished.wait(timeout_s)

    def done(self) -> bool:
        return self._finished.is_set()

    def status(self) -> RunStatus:
        with self._lock:
            if self._final is not None:
                return self._final
            return self._status(running=True)
