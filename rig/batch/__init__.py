"""Batch re-tracking of recordings on Dask distributed: ``rig batch``, and its Python API.

A lab re-tracks its archive when the tracker improves or a calibration is
corrected: hundreds of recordings, one Dask task each, on a laptop (a
``LocalCluster``), a few workstations or a cluster (a scheduler address, or
dask-jobqueue; ``deploy/batch/``). Each task runs the path of ``rig replay``
in one process (:mod:`rig.batch.task`); the batch plans what to do, skipping
what is up to date (:mod:`rig.batch.plan`), runs it and writes ``summary.json``
and ``summary.csv`` (:mod:`rig.batch.run`). ``rig bench batch`` measures it
(:mod:`rig.batch.bench`).

From a notebook with its own client::

    from dask.distributed import Client
    from rig.batch import plan_batch, run_batch, submit

    client = Client("tcp://scheduler:8786")
    plan = plan_batch(["/data/archive"], "/data/retracked")  # skips what is up to date
    report = run_batch(plan, client=client)                  # waits; writes the summary files
    # or, without waiting: futures = submit(client, plan); client.gather(futures) -> RecordingSummary list

Dask itself (``distributed``) is an optional dependency (``pip install
'facetrack[batch]'``); this package imports it only when a batch runs.
"""

from rig.batch.plan import (BatchError, BatchItem, BatchPlan, find_recordings, load_landmarks, plan_batch, plan_items,
                            up_to_date)
from rig.batch.run import (BatchProgress, BatchReport, THREAD_ENV, local_cluster, remove_partials, run_batch, submit,
                           write_summary)
from rig.batch.task import RecordingSummary, track_recording

__all__ = ["BatchError", "BatchItem", "BatchPlan", "BatchProgress", "BatchReport", "RecordingSummary", "THREAD_ENV",
           "find_recordings", "load_landmarks", "local_cluster", "plan_batch", "plan_items", "remove_partials",
           "run_batch", "submit", "track_recording", "up_to_date", "write_summary"]
