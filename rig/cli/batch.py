"""``rig batch``: re-track many recordings on Dask distributed, one task per recording.

::

    rig batch REC.h5... | DIR --out DIR [--scheduler ADDR] [--workers N] [--calibration CAL.yaml]
              [--landmarks auto|FILE] [--force]

Each recording is decoded and tracked as ``rig replay`` does it (:mod:`rig.batch.task`), into
``OUT/<name>.h5`` (a folder's recordings keep their sub-folders); ``OUT/summary.json`` and
``OUT/summary.csv`` get a row per recording. Results that are complete and newer than their recording
(and the calibration given) are skipped; a recording that fails is reported and the others go on; the
exit status is 1 when any failed. Without ``--scheduler`` a local cluster runs one worker process per core.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time

from rig.cli.errors import CommandError

__all__ = ["add_parser", "cmd_batch", "ProgressBar"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``batch`` to the ``rig`` command's subparsers."""
    p = subparsers.add_parser("batch", help="re-track many recordings on Dask (a local cluster or a scheduler)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("recordings", nargs="+", metavar="REC.h5|DIR", help="recordings, or folders of them (searched "
                   "recursively for *.h5)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the results and summary.json / .csv")
    p.add_argument("--scheduler", metavar="ADDR", help="a running Dask scheduler (tcp://host:8786); default: a "
                   "local cluster")
    p.add_argument("--workers", type=int, metavar="N", help="local cluster: worker processes (default one per "
                   "core); with --scheduler: wait for N workers before starting")
    p.add_argument("--calibration", metavar="CAL.yaml", help="decode with this calibration instead of each "
                   "recording's own (a corrected one)")
    p.add_argument("--landmarks", metavar="auto|FILE", help="first frame's iBUG-68 landmarks for every recording "
                   "(JSON, mm), or 'auto': the tracker finds the face in each recording's scans; default: the "
                   "simulated subject's for recordings of the simulated rig, found for a real rig's")
    p.add_argument("--force", action="store_true", help="track every recording, also those up to date")
    p.set_defaults(func=cmd_batch)
    return p


def _clock(seconds: float | None) -> str:
    if seconds is None:
        return "--:--"
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class ProgressBar:
    """The batch's progress on a terminal: one line redrawn (or, to a file or a log, a line each time a
    recording is done and at least every ``every_s``)."""

    def __init__(self, stream=None, width: int = 24, every_s: float = 30.0):
        self.stream = sys.stderr if stream is None else stream
        self.width = width
        self.every_s = every_s
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_done = -1
        self._last_line = -math.inf

    def line(self, p) -> str:
        """The progress line of a :class:`rig.batch.BatchProgress`."""
        filled = int(self.width * p.done / p.total) if p.total else self.width
        extra = ", ".join(f"{n} {what}" for n, what in ((p.skipped, "skipped"), (p.failed, "failed")) if n)
        return (f"[{'#' * filled}{'.' * (self.width - filled)}] {p.done}/{p.total} recordings"
                f"{f' ({extra})' if extra else ''}  {p.frames_per_second:.1f} frames/s  "
                f"{_clock(p.elapsed_s)} elapsed, {_clock(p.eta_s)} left")

    def __call__(self, p) -> None:
        if self.tty:
            self.stream.write("\r" + self.line(p) + "\x1b[K")
            self.stream.flush()
        elif p.done != self._last_done or time.monotonic() - self._last_line >= self.every_s:
            self.stream.write(self.line(p) + "\n")
            self.stream.flush()
            self._last_line = time.monotonic()
        self._last_done = p.done

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _on_start(dashboard, n_workers: int) -> None:
    hint = ""
    try:
        import bokeh  # noqa: F401 (the dashboard needs it)
    except ImportError:
        hint = " (served only with bokeh installed: pip install bokeh)"
    print(f"dask: {n_workers} workers; dashboard {dashboard or 'none'}{hint}", flush=True)


def cmd_batch(args) -> int:
    """Plan, run, report; 0 when every recording is tracked or up to date, 1 when any failed, 2 on bad input."""
    from rig.batch import BatchError, plan_batch, run_batch
    from rig.batch.run import require_distributed

    try:
        require_distributed()
        if args.workers is not None and args.workers < 1:
            raise BatchError(f"--workers: expected an integer >= 1, got {args.workers}")
        plan = plan_batch(args.recordings, args.out, calibration=args.calibration, landmarks=args.landmarks,
                          force=args.force)
    except BatchError as exc:
        raise CommandError(str(exc)) from exc
    print(f"{plan.n_recordings} recordings: {len(plan.to_run)} to track, skipped {len(plan.up_to_date)} up to date",
          flush=True)
    client = None
    if plan.to_run and args.scheduler is not None:
        import distributed

        try:
            client = distributed.Client(args.scheduler, timeout="30s")
        except (OSError, TimeoutError) as exc:
            raise CommandError(f"--scheduler {args.scheduler}: can't connect ({exc})") from exc
        if args.workers is not None:
            print(f"waiting for {args.workers} workers at {args.scheduler}", flush=True)
            client.wait_for_workers(args.workers)
    bar = ProgressBar()
    try:
        report = run_batch(plan, client=client, workers=args.workers, progress=bar if plan.to_run else None,
                           on_start=_on_start if plan.to_run else None, stop=threading.Event())
    except BatchError as exc:
        raise CommandError(str(exc)) from exc
    except KeyboardInterrupt:
        print(f"\nrig batch: interrupted; the recordings finished are in {args.out}, run the same command again "
              "to track the rest", file=sys.stderr)
        return 130
    finally:
        bar.close()
        if client is not None:
            client.close()
    for s in report.summaries:
        if s.status == "failed":
            print(f"  failed: {s.recording}: {s.error}", file=sys.stderr)
    rate = (f" in {report.seconds:.1f} s ({report.frames_per_second:.2f} frames/s on {report.n_workers} workers)"
            if plan.to_run else "")
    print(f"tracked {report.count('tracked')}, skipped {report.count('skipped')} up to date, failed "
          f"{report.count('failed')} of {len(report.summaries)} recordings{rate}; summary {report.summary_csv}")
    return 0 if report.ok else 1


def add_bench_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``batch`` to the ``rig bench`` subparsers."""
    p = subparsers.add_parser("batch", help="batch re-tracking on Dask: frames/s on 1 and 2 workers, scheduler "
                              "overhead, decode vs tracking time; last line JSON")
    p.add_argument("--recordings", type=int, default=4, help="recordings (default 4)")
    p.add_argument("--sets", type=int, default=6, help="phase-shift sets per recording (default 6)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-replay", action="store_true", help="leave out the rig replay peer")
    p.set_defaults(func=bench_command)
    return p


def bench_command(args) -> int:
    """The handler of ``rig bench batch``."""
    from rig.batch.run import require_distributed

    try:
        require_distributed()
    except ValueError as exc:
        raise CommandError(str(exc)) from exc
    if args.recordings < 2 or args.sets < 2:
        raise CommandError(f"--recordings, --sets: expected at least 2 each, got {args.recordings}, {args.sets}")
    from rig.batch.bench import batch_benchmark

    figures = batch_benchmark(args.recordings, args.sets, seed=args.seed, replay=not args.no_replay)
    print(json.dumps(figures))
    return 0
