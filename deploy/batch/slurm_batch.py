#!/usr/bin/env python3
"""Re-track a lab's archive on a SLURM cluster: dask-jobqueue starts the workers as SLURM jobs.

Run it on the login node (or in a small job of its own) with facetrack installed with the batch extra and
dask-jobqueue (``pip install 'facetrack[batch]' dask-jobqueue``), from a file system the compute nodes see too::

    python deploy/batch/slurm_batch.py /data/archive --out /data/retracked --jobs 8 --cores 16

Each SLURM job holds ``--cores`` worker processes of one thread each (a worker is one core; the thread
pools of BLAS, OpenMP and numba are set to one thread in the job script, before Python starts). The
script plans the batch (skipping what is up to date), prints the dashboard's address, runs it and writes
``summary.json`` / ``summary.csv`` under ``--out``; it exits 1 when a recording failed, like ``rig batch``.
Edit the queue, account, memory and walltime for your site (or set them in ``~/.config/dask/jobqueue.yaml``).
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recordings", nargs="+", help="recordings, or folders of them")
    parser.add_argument("--out", required=True, help="folder for the results and the summary")
    parser.add_argument("--jobs", type=int, default=4, help="SLURM jobs (default 4)")
    parser.add_argument("--cores", type=int, default=16, help="cores, hence worker processes, per job (default 16)")
    parser.add_argument("--memory-per-core-gb", type=float, default=2.0, help="memory per worker, GB (default 2: "
                        "a worker peaks at about 0.5 GB with its decoder and tracker)")
    parser.add_argument("--queue", default=None, help="partition (#SBATCH -p)")
    parser.add_argument("--account", default=None, help="account (#SBATCH -A)")
    parser.add_argument("--walltime", default="08:00:00", help="per job (default 8 h)")
    parser.add_argument("--venv", default="/opt/facetrack/venv", help="the environment facetrack is installed in")
    parser.add_argument("--force", action="store_true", help="track every recording, also those up to date")
    args = parser.parse_args(argv)

    from dask.distributed import Client
    from dask_jobqueue import SLURMCluster

    from rig.batch import THREAD_ENV, plan_batch, run_batch
    from rig.cli.batch import ProgressBar

    plan = plan_batch(args.recordings, args.out, force=args.force)
    print(f"{plan.n_recordings} recordings: {len(plan.to_run)} to track, skipped {len(plan.up_to_date)} up to date")
    if not plan.to_run:
        return 0
    cluster = SLURMCluster(
        cores=args.cores, processes=args.cores,  # one thread per worker process
        memory=f"{args.memory_per_core_gb * args.cores:g}GB", queue=args.queue, account=args.account,
        walltime=args.walltime,
        job_script_prologue=[f"source {args.venv}/bin/activate",
                             *(f"export {k}={v}" for k, v in THREAD_ENV.items())],
        local_directory="$TMPDIR", log_directory="dask-logs")  # a job ending at its walltime mid-task: retried
    print(cluster.job_script())
    cluster.scale(jobs=args.jobs)
    with cluster, Client(cluster) as client:
        print(f"dashboard {client.dashboard_link}; waiting for the first workers")
        client.wait_for_workers(1)
        bar = ProgressBar()
        try:
            report = run_batch(plan, client=client, progress=bar)
        finally:
            bar.close()
    for s in report.summaries:
        if s.status == "failed":
            print(f"  failed: {s.recording}: {s.error}", file=sys.stderr)
    print(f"tracked {report.count('tracked')}, skipped {report.count('skipped')}, failed {report.count('failed')} "
          f"in {report.seconds:.0f} s; summary {report.summary_csv}")
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
