"""``rig bench batch``: batch re-tracking throughput on 1 and on 2 workers, the scheduler's cost, where time goes.

What it does, in one run:

1. **Recordings.** The simulated rig renders ``--recordings x --sets`` phase-shift
   sets of a synthetic smile into one recording (simulated clock), which is cut
   into ``--recordings`` recordings of ``--sets`` sets each
   (:func:`make_recordings`): different frames, the same rig.
2. **1 worker, then 2 workers.** The first recording is tracked once in this
   process (the numba kernels compiled into their cache, in a fresh install). A
   LocalCluster of one worker process (one thread) then re-tracks all of them,
   and one of two workers does the same again (fresh results folders). Each
   worker first tracks the first recording once (its imports, the kernels loaded
   from numba's cache, its decoder built), so the figures are those of a worker
   past its first task, as in a long batch. ``frames_per_second_*`` is every recording's 3D frames over the wall
   time from submitting the first task to the last result; ``scaling`` their ratio.
3. **The scheduler's overhead per task**: 200 empty tasks through the 2-worker
   cluster (``scheduler_overhead_ms_per_task``, their wall time over their
   number), and, for the real tasks on one worker, the wall time the tasks
   themselves did not account for, per task (``dispatch_overhead_ms_per_task``).
4. **Where a worker's time goes**, over the tasks of both runs: decoding the sets
   (``decode_fraction``), tracking the scans (``track_fraction``) and the rest
   (``other_fraction``: reading the recording, building the decoder (seconds, once
   per worker and calibration), the subject, writing the results); from the results
   files, the tracker's first frame (its initialization, ``track_init_s``) and the
   later frames (``track_ms_per_frame``); and the CPU time of the tasks
   (``frames_per_cpu_second``, and ``cpu_fraction_of_task_time``: below 1 when the
   workers waited for a CPU the machine gave to something else).
5. **The peer**: ``rig replay`` (the pipeline: decoder process, ZeroMQ, tracking
   worker process) of the first recording, its 3D frames per second
   (``replay_frames_per_second``; ``--no-replay`` leaves it out).

Both cores are shared with whatever else the machine runs; ``load_average`` gives
the 1-minute load at the start and the end (on a 2-core machine a load above 2
means the workers waited for a CPU, and ``scaling`` says more about the machine
than about the batch). The last line printed is the JSON object of the figures.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["make_recordings", "split_recording", "batch_benchmark"]

BENCH_SUBJECT = {"kind": "smile", "n_frames": 60, "seed": 5, "period_frames": 40}


def split_recording(source: str | os.PathLike, folder: str | os.PathLike, n_parts: int, prefix: str = "rec"
                    ) -> list[Path]:
    """Cut a recording into ``n_parts`` recordings of whole phase-shift sets (the last ones get the rest).

    Each part keeps the frames' trigger indices, timestamps and pattern indices, and the source's
    calibration, pattern specification and rig settings (a simulated subject too), so each part replays
    as that stretch of the original did.

    Returns
    -------
    the parts' paths, ``FOLDER/PREFIX_00.h5``, ...
    """
    from rig.record import Recorder, Recording

    folder = Path(folder)
    paths = []
    with Recording.open(source) as rec:
        per_set = rec.spec.n_patterns
        n_sets = rec.n_frames // per_set
        if not 1 <= n_parts <= n_sets:
            raise ValueError(f"n_parts: expected 1..{n_sets} (the recording's sets), got {n_parts}")
        bounds = np.linspace(0, n_sets, n_parts + 1).astype(int) * per_set
        for k in range(n_parts):
            path = folder / f"{prefix}_{k:02d}.h5"
            with Recorder(path, rec.calibration, rec.spec, rec.settings, flush_every=per_set) as out:
                for frame in rec.iter_frames(int(bounds[k]), int(bounds[k + 1])):
                    out.write(frame)
            paths.append(path)
    return paths


def make_recordings(folder: str | os.PathLike, n_recordings: int, n_sets: int, subject: dict | None = None,
                    seed: int = 0) -> list[Path]:
    """``n_recordings`` recordings of ``n_sets`` sets each of the simulated rig (one rendering, cut)."""
    from rig.pipeline.bench import render_recording

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    whole = folder / ".whole.h5"
    description = dict(BENCH_SUBJECT if subject is None else subject)
    description["n_frames"] = max(int(description.get("n_frames", 60)), n_recordings * n_sets + 2)
    render_recording(whole, n_recordings * n_sets, description, seed, log=lambda m: None)
    try:
        return split_recording(whole, folder, n_recordings)
    finally:
        whole.unlink(missing_ok=True)


def track_recording(recording, results):
    """:func:`rig.batch.task.track_recording` (imported when the benchmark runs)."""
    from rig.batch.task import track_recording as track

    return track(recording, results)


def _noop(x):
    return x


def _max_rss_mb() -> float | None:
    """The peak resident memory of this (worker) process, MB (Linux's VmHWM; ``ru_maxrss`` would carry the
    parent's peak across the spawn)."""
    try:
        with open("/proc/self/status") as fh:
            line = next(x for x in fh if x.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return None
    return int(line.split()[1]) / 1e3


def _run_on(n_workers: int, recordings, out: Path) -> dict:
    """One batch of ``recordings`` on a fresh LocalCluster of ``n_workers``; its figures and summaries."""
    import distributed

    from rig.batch.plan import plan_batch
    from rig.batch.run import local_cluster, run_batch

    plan = plan_batch(recordings, out)
    with local_cluster(n_workers, dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        client.wait_for_workers(n_workers)
        # each worker tracks the first recording once (imports, numba's cache, its decoder): the batch measured
        # after it is what a long batch is on a worker, past its first task
        warm = out / "warm-up"
        warm.mkdir(parents=True, exist_ok=True)
        client.gather([client.submit(track_recording, recordings[0], str(warm / f"{k}.h5"), workers=[address],
                                     allow_other_workers=False, pure=False)
                       for k, address in enumerate(client.scheduler_info()["workers"])])
        report = run_batch(plan, client=client, poll_s=0.05)
        rss = max((v for v in client.run(_max_rss_mb).values() if v is not None), default=None)
        overhead = None
        if n_workers == 2:
            n = 200
            t0 = time.perf_counter()
            client.gather([client.submit(_noop, k, pure=False) for k in range(n)])
            overhead = 1e3 * (time.perf_counter() - t0) / n
    failed = [s for s in report.summaries if s.status != "tracked"]
    if failed:
        raise RuntimeError(f"the benchmark's batch failed on {failed[0].recording}: {failed[0].error}")
    return {"report": report, "noop_ms": overhead, "rss_mb": rss}


def _replay_peer(recording: Path, out: Path) -> float:
    """3D frames per second of ``rig replay`` (the pipeline) of one recording."""
    from rig.pipeline import Pipeline

    p = Pipeline(str(recording), results_path=out)
    t0 = time.perf_counter()
    p.start()
    p.wait()
    dt = time.perf_counter() - t0
    s = p.status()
    if s.state != "finished":
        raise RuntimeError(f"rig replay of {recording} failed: {s.error}")
    return s.results / dt


def _results_figures(reports) -> dict:
    """From the results files: the tracker's first frame (its initialization) against its later frames
    (wall ms, and the share of a recording's tracking time the first frame takes), and the kB written per
    tracked frame (the triangles, written once, left out)."""
    from rig.pipeline.results import load_results

    first, later, init_share, kb = [], [], [], []
    for report in reports:
        for s in report.summaries:
            r = load_results(s.results)
            if len(r.track_ms) > 1:
                first.append(r.track_ms[0] / 1e3)
                later.extend(r.track_ms[1:].tolist())
                init_share.append(r.track_ms[0] / r.track_ms.sum())
                kb.append((os.path.getsize(s.results) - r.faces.nbytes) / len(r.track_ms) / 1e3)
    med = lambda v: float(np.median(v)) if v else float("nan")  # noqa: E731
    return {"track_init_s": med(first), "track_ms_per_frame": med(later), "init_share": med(init_share),
            "results_kb_per_frame": med(kb)}


def _cost_figures(tasks, results: dict) -> dict:
    """Where the workers' time went (wall and CPU), and the CPU cost of a recording's parts.

    The CPU split of tracking into the first frame and the later ones takes the share the first frame
    had of the tracking's wall time (both suffered the same load)."""
    frames = sum(s.frames for s in tasks)
    busy, cpu = sum(s.seconds for s in tasks), sum(s.cpu_seconds for s in tasks)
    decode, track = sum(s.decode_seconds for s in tasks), sum(s.track_seconds for s in tasks)
    decode_cpu, track_cpu = sum(s.decode_cpu_seconds for s in tasks), sum(s.track_cpu_seconds for s in tasks)
    share = results["init_share"]
    return {
        "decode_fraction": decode / busy, "track_fraction": track / busy, "other_fraction": 1 - (decode + track) / busy,
        "decode_cpu_fraction": decode_cpu / cpu, "track_cpu_fraction": track_cpu / cpu,
        "cpu_fraction_of_task_time": cpu / busy, "frames_per_cpu_second": frames / cpu,
        "decode_ms_per_frame": 1e3 * decode / frames, "decode_cpu_ms_per_frame": 1e3 * decode_cpu / frames,
        "track_init_cpu_s": track_cpu * share / len(tasks),
        "track_cpu_ms_per_frame": 1e3 * track_cpu * (1 - share) / (frames - len(tasks)),
        "other_cpu_s_per_recording": (cpu - decode_cpu - track_cpu) / len(tasks),
        "other_s_per_recording": (busy - decode - track) / len(tasks),
        "task_seconds_median": float(np.median([s.seconds for s in tasks])),
    }


def batch_benchmark(n_recordings: int = 4, n_sets: int = 6, seed: int = 0, replay: bool = True, directory=None,
                    log=print) -> dict:
    """Run the benchmark (see the module docstring); returns the figures."""
    from rig.batch.run import THREAD_ENV

    os.environ.update(THREAD_ENV)  # the peer's processes and the workers: one thread each
    out = {"recordings": n_recordings, "sets_per_recording": n_sets, "cpus": os.cpu_count(),
           "load_average_start": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        tmp = Path(tmp)
        log(f"rendering {n_recordings} recordings of {n_sets} sets of the simulated rig...")
        t0 = time.perf_counter()
        recordings = make_recordings(tmp / "recordings", n_recordings, n_sets, seed=seed)
        log(f"  {time.perf_counter() - t0:.0f} s")
        frames = n_recordings * n_sets
        log("warming the numba cache (the first recording tracked in this process)...")
        warm = track_recording(recordings[0], tmp / "warm.h5")
        if warm.status != "tracked":
            raise RuntimeError(f"the benchmark's recording failed: {warm.error}")
        runs = {}
        for n in (1, 2):
            log(f"batch on {n} worker{'s' if n > 1 else ''}...")
            runs[n] = _run_on(n, [str(p) for p in recordings], tmp / f"out_{n}")
            r = runs[n]["report"]
            log(f"  {r.seconds:.1f} s, {frames / r.seconds:.2f} frames/s")
        one, two = runs[1]["report"], runs[2]["report"]
        fps1, fps2 = frames / one.seconds, frames / two.seconds
        results = _results_figures((one, two))
        rss = [runs[n]["rss_mb"] for n in (1, 2) if runs[n]["rss_mb"] is not None]
        out.update(
            frames_per_second_1_worker=fps1, frames_per_second_2_workers=fps2, scaling=fps2 / fps1,
            scheduler_overhead_ms_per_task=runs[2]["noop_ms"],
            dispatch_overhead_ms_per_task=1e3 * max(0.0, one.seconds - sum(s.seconds for s in one.summaries))
            / n_recordings,
            **_cost_figures([s for r in (one, two) for s in r.summaries], results),
            track_init_s=results["track_init_s"], track_ms_per_frame=results["track_ms_per_frame"],
            recording_mb_per_frame=float(np.mean([p.stat().st_size for p in recordings])) / 1e6 / n_sets,
            results_kb_per_frame=results["results_kb_per_frame"], worker_rss_mb_max=max(rss) if rss else None)
        log(f"  scaling {out['scaling']:.2f}x; empty task {out['scheduler_overhead_ms_per_task']:.1f} ms; worker "
            f"time: decode {100 * out['decode_fraction']:.0f} %, tracking {100 * out['track_fraction']:.0f} %, "
            f"other {100 * out['other_fraction']:.0f} %; CPU per recording: {out['other_cpu_s_per_recording']:.1f} s "
            f"+ tracker start {out['track_init_cpu_s']:.1f} s + per frame {out['decode_cpu_ms_per_frame']:.0f} ms "
            f"decode, {out['track_cpu_ms_per_frame']:.0f} ms tracking (the tasks had "
            f"{100 * out['cpu_fraction_of_task_time']:.0f} % of a CPU)")
        if replay:
            log("peer: rig replay (the pipeline) of the first recording...")
            out["replay_frames_per_second"] = _replay_peer(recordings[0], tmp / "replay.h5")
            log(f"  {out['replay_frames_per_second']:.2f} frames/s")
    out["load_average_end"] = round(os.getloadavg()[0], 2)
    return out
