"""The tracking worker: an OS process that tracks the scans the decoder streams to it.

``python -m tracker.worker --scans ADDR --results ADDR`` (or ``tracker worker ...``):

- connects to the decoder's lossless scan channel (``--scans``, a
  :class:`rig.stream.ScanServer`) with a credit window (``--window`` scans
  may wait for it; the decoder waits for its credit: backpressure);
- initializes :class:`tracker.registration.hierarchy.Tracker` on the scan
  that carries the first frame's landmarks (the session's first scan; a
  restarted worker gets it again first, so tracking resumes), or, when no
  landmarks come, on the first scan with a face in it (found by
  :mod:`tracker.registration.autoinit`), and tracks every later scan;
- loses the face after ``LOST_AFTER`` failed frames in a row (the head
  turned away, the person stood up, an empty frame) and initializes again by
  itself on the next scan with a face; results in between are marked
  (``failed``, ``face_in_view`` False, ``message`` "no face in view: ...")
  and the heartbeats' ``face`` says "no face in view" (the scans still come
  and are acked: recording never waits for the tracker);
- sends one ``result`` per scan (the tracked meshes, parameters, pose,
  residual, timing; wire format :mod:`rig.stream.wire`) and a ``heartbeat``
  every ``--heartbeat-s`` from a thread of its own (so it beats while a frame
  is being tracked) to the service's event channel (``--results``);
- acks each scan after its result is sent (the decoder keeps unacked scans
  for the next worker);
- drops a malformed or foreign message, counts it (``malformed`` in its
  heartbeats) and goes on;
- exits on a ``stop`` control message, when its parent process is gone, or
  after ``--idle-timeout-s`` without a word from the decoder.

The worker speaks the wire format of :mod:`rig.stream`; the numerical core
(:mod:`tracker.model`, :mod:`tracker.registration`) imports nothing from rig.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import zlib

import numpy as np

__all__ = ["run_worker", "ScanTracker", "tracking_texture", "add_parser", "main", "LOST_AFTER", "NO_FACE"]

#: failed frames in a row after which the worker drops the tracker and initializes again on the next scan
#: with a face (one failed frame is often a glitch that the next frame, tracked from the last good one, undoes)
LOST_AFTER = 2
#: the status (heartbeats' ``face``) and the results' message prefix while no face is tracked
NO_FACE = "no face in view"
#: s of scan time between searches for a face while none is in view (a search costs 1-3 s of CPU; the scans
#: in between are marked, not searched, so the worker keeps up)
SEARCH_EVERY_S = 0.5


def tracking_texture(xyz: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """The scan texture as the tracker takes it: scaled to [0, 1] by its peak on valid points, NaN elsewhere.

    Parameters
    ----------
    xyz : (H, W, 3) float, mm, NaN where invalid
    texture : (H, W) float, DN (the decoder's ``A + B``)

    Returns
    -------
    (H, W) float32 (the same as :meth:`rig.sim.subject.SyntheticSequence.fringe_scan` gives)
    """
    xyz = np.asarray(xyz)
    tex = np.asarray(texture, dtype=np.float32)
    if xyz.ndim != 3 or xyz.shape[2] != 3 or tex.shape != xyz.shape[:2]:
        raise ValueError(f"xyz, texture: expected (H, W, 3) and (H, W), got {xyz.shape} and {tex.shape}")
    valid = np.isfinite(xyz[..., 2])
    peak = float(tex[valid].max()) if valid.any() else 1.0
    return np.where(valid, tex / max(peak, 1e-6), np.nan).astype(np.float32)


def _landmarks(meta) -> dict | None:
    lm = meta.get("landmarks")
    if not isinstance(lm, dict) or not lm:
        return None
    return {int(k): v for k, v in lm.items()}


def _landmark_sigma(meta) -> float | None:
    """The landmarks' error per axis (mm) as given with them, or None (the tracker's default)."""
    sigma = meta.get("landmark_sigma_mm")
    return None if sigma is None else float(sigma)


def _load_resume(path) -> dict | None:
    """The state a restarted worker resumes from (an .npz: parameters, rotation, translation, fine_vertices)."""
    if path is None:
        return None
    with np.load(path, allow_pickle=False) as z:
        missing = {"parameters", "rotation", "translation", "fine_vertices"} - set(z.files)
        if missing:
            raise ValueError(f"resume {path}: missing arrays {sorted(missing)}")
        return {k: np.array(z[k], dtype=np.float64) for k in ("parameters", "rotation", "translation", "fine_vertices")}


def _track(tracker, landmarks, xyz, texture, resume_state, landmark_sigma_mm=None):
    """Initialize a new tracker on a scan with ``landmarks`` (or, without a tracker and landmarks, on the face
    found in the scan), or track the scan with the current one.

    ``landmark_sigma_mm``: the given landmarks' error per axis (None: the tracker's default).

    Returns ``(tracker, frame, message)``: the tracker to go on with (None after a failed
    initialization), the tracked frame (None when the scan gave none) and why not.
    """
    from tracker.registration.hierarchy import LandmarkError, NoFaceError, Tracker
    from tracker.registration.surface import ScanError

    init = landmarks is not None or tracker is None
    frame = None
    message = ""
    try:
        if init:
            tracker = Tracker()
            sigma = landmark_sigma_mm if landmarks is not None else None
            frame = tracker.initialize(xyz, landmarks, texture, landmark_sigma_mm=sigma)
            if resume_state is not None:
                tracker.resume(*(resume_state[k] for k in ("parameters", "rotation", "translation", "fine_vertices")))
        else:
            frame = tracker.track(xyz, texture)
    except NoFaceError as exc:
        message = f"{NO_FACE}: {exc}"
        tracker = None
    except (LandmarkError, ScanError) as exc:
        message = f"initialization failed: {exc}" if init else str(exc)
        if init:
            tracker = None
    return tracker, frame, message


class ScanTracker:
    """The worker's tracking state: one scan message in, one result (meta, arrays) out.

    The tracking worker process runs one over the scans it receives; ``rig batch``
    (:mod:`rig.batch.task`) runs one in a Dask task over a recording's scans, so both
    track a scan with the same calls and give the same result.

    Parameters
    ----------
    generation : int, copied into each result's meta (the worker's restart count)
    delay_s : float, s, extra time per scan (a slower tracker, for tests)
    resume_state : dict or None, a previous worker's last good frame (see ``--resume``)
    stats : dict with int counters ``received``, ``tracked``, ``failed`` (updated here)
    """

    def __init__(self, generation: int, delay_s: float, resume_state: dict | None, stats: dict):
        self.generation, self.delay_s, self.resume_state, self.stats = int(generation), delay_s, resume_state, stats
        self.tracker = None
        self.faces_sent = False
        self.failed_in_a_row = 0
        self.initialized_once = False
        self.faces, self.parameter_names = None, ()
        self.last_search = None  # set time of the last search that found no face
        self.stats.setdefault("face", "waiting for the first face")
        self.stats.setdefault("reinitialized", 0)

    def _step(self, landmarks, xyz, texture, set_time=None, landmark_sigma_mm=None):
        """Track (or initialize on) one scan; keeps the face's state: (frame or None, message, initialized
        on it)."""
        init = landmarks is not None or self.tracker is None
        if (init and landmarks is None and self.last_search is not None and set_time is not None
                and 0.0 <= set_time - self.last_search < SEARCH_EVERY_S):
            return None, f"{NO_FACE}: next search {SEARCH_EVERY_S} s after the last", False
        resume = None if self.initialized_once else self.resume_state  # a restarted worker's first init only
        self.tracker, frame, message = _track(self.tracker, landmarks, xyz, texture, resume, landmark_sigma_mm)
        if init and landmarks is None:
            self.last_search = None if frame is not None or set_time is None else float(set_time)
        if init and frame is not None:
            self.stats["reinitialized"] += int(self.initialized_once)
            self.initialized_once = True
            self.faces, self.parameter_names = self.tracker.template.fine_faces, self.tracker.model.names
        if frame is not None and not frame.failed:
            self.failed_in_a_row = 0
            self.stats["face"] = "tracking"
            return frame, message, init
        self.failed_in_a_row += 1
        if self.tracker is not None and self.failed_in_a_row >= LOST_AFTER:
            self.tracker = None  # lost: initialize again on the next scan with a face
            message = f"{NO_FACE}: {LOST_AFTER} frames in a row not tracked ({frame.message if frame else message})"
        if self.tracker is None and self.initialized_once:
            self.stats["face"] = NO_FACE
        return frame, message, init

    def result(self, msg) -> tuple[dict, dict]:
        """Track the scan of ``msg``; the result's meta and arrays (wire format of :mod:`rig.stream.wire`)."""
        self.stats["received"] += 1
        t0 = time.perf_counter()
        xyz = msg.arrays["xyz"]
        crc = zlib.crc32(xyz.data) & 0xFFFFFFFF
        texture = tracking_texture(xyz, msg.arrays["texture"])
        landmarks = _landmarks(msg.meta)
        set_time = msg.meta.get("set_time")
        frame, message, init = self._step(landmarks, xyz, texture, None if set_time is None else float(set_time),
                                          _landmark_sigma(msg.meta))
        if self.delay_s > 0:
            time.sleep(self.delay_s)
        meta = {"set_index": int(msg.meta["set_index"]), "set_time": msg.meta.get("set_time"),
                "host_time": float(msg.meta["host_time"]), "generation": self.generation,
                "scan_seq": msg.seq, "scan_crc32": crc, "init": bool(init and frame is not None),
                "scan_ok": bool(msg.meta["ok"]), "auto_init": bool(init and landmarks is None and frame is not None),
                "worker_ms": 1e3 * (time.perf_counter() - t0)}
        if frame is None:
            self.stats["failed"] += 1
            meta.update(failed=True, recovered=False, residual_rms_mm=None, inlier_fraction=0.0,
                        message=message, frame=-1, timing_ms={}, face_in_view=False)
            return meta, {"fine_vertices": np.zeros((0, 3), np.float32), "parameters": np.zeros(0)}
        self.stats["tracked"] += 1
        self.stats["failed"] += int(frame.failed)
        meta.update(failed=bool(frame.failed), recovered=bool(frame.recovered),
                    residual_rms_mm=float(frame.residual_rms_mm),
                    inlier_fraction=float(frame.inlier_fraction), message=message or frame.message,
                    frame=int(frame.index), timing_ms=dict(frame.timing_ms), face_in_view=not frame.failed)
        arrays = {"fine_vertices": frame.fine_vertices, "coarse_vertices": frame.coarse_vertices,
                  "parameters": np.asarray(frame.parameters, np.float64),
                  "rotation": np.asarray(frame.rotation, np.float64),
                  "translation": np.asarray(frame.translation, np.float64)}
        if not self.faces_sent:
            arrays["faces"] = self.faces.astype(np.int32)
            meta["parameter_names"] = list(self.parameter_names)
            self.faces_sent = True
        return meta, arrays


def run_worker(scans: str, results: str, window: int = 2, heartbeat_s: float = 0.5, generation: int = 0,
               idle_timeout_s: float | None = None, delay_s: float = 0.0, parent_pid: int | None = None,
               resume: str | None = None) -> int:
    """Run the worker until stopped; returns the exit status (0).

    Parameters
    ----------
    scans : str, the decoder's scan endpoint (ScanServer)
    results : str, the service's event endpoint (EventReceiver)
    window : int, credit window (scans sent ahead)
    heartbeat_s : float, s, heartbeat period
    generation : int, how many workers ran before this one in the session (copied into results)
    idle_timeout_s : float or None, s: exit after this long without a message from the decoder
    delay_s : float, s, extra time per scan (to make a slow tracker for tests and benchmarks)
    parent_pid : int or None: exit when this process is gone (default: the parent at start)
    resume : path of an .npz with the last good frame of a previous worker (``parameters``, ``rotation``,
        ``translation``, ``fine_vertices``): after initializing on the first scan, carry on from it
    """
    import zmq

    from rig.stream import ChannelClosed, EventSender, HeartbeatThread, ScanClient, process_alive

    parent = os.getppid() if parent_pid is None else int(parent_pid)
    resume_state = _load_resume(resume)
    context = zmq.Context()
    stats = {"received": 0, "tracked": 0, "failed": 0, "malformed": 0, "generation": int(generation)}
    beat = HeartbeatThread(context, results, "worker", heartbeat_s, stats=lambda: stats).start()
    worker = ScanTracker(generation, delay_s, resume_state, stats)
    try:
        with ScanClient(context, scans, window) as client, EventSender(context, results, timeout_s=60.0) as events:
            while True:
                msg = client.recv(0.25)
                stats["malformed"] = client.stats["malformed"]
                if not process_alive(parent):
                    break
                if msg is None:
                    if idle_timeout_s is not None and time.monotonic() - client.last_seen > idle_timeout_s:
                        break
                    continue
                if msg.kind == "control":
                    if msg.meta.get("command") == "stop":
                        break
                    continue
                meta, arrays = worker.result(msg)
                try:
                    events.send("result", meta, arrays)
                except ChannelClosed:
                    break  # the service is gone: the scan stays unacked for the next worker
                client.ack(msg.seq)
    finally:
        beat.stop()
        context.term()
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scans", required=True, metavar="ADDR", help="the decoder's scan endpoint (tcp://...)")
    p.add_argument("--results", required=True, metavar="ADDR", help="the service's event endpoint (tcp://...)")
    p.add_argument("--window", type=int, default=2, help="scans the decoder may send ahead (credit)")
    p.add_argument("--heartbeat-s", type=float, default=0.5, help="heartbeat period, s")
    p.add_argument("--generation", type=int, default=0, help="workers that ran before this one")
    p.add_argument("--idle-timeout-s", type=float, default=None, help="exit after this long without a message")
    p.add_argument("--delay-s", type=float, default=0.0, help="extra seconds per scan (a slower tracker)")
    p.add_argument("--parent-pid", type=int, default=None, help="exit when this process is gone")
    p.add_argument("--resume", default=None, metavar="STATE.npz", help="a previous worker's last good frame")


def _command(args) -> int:
    return run_worker(args.scans, args.results, window=args.window, heartbeat_s=args.heartbeat_s,
                      generation=args.generation, idle_timeout_s=args.idle_timeout_s, delay_s=args.delay_s,
                      parent_pid=args.parent_pid, resume=args.resume)


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``tracker worker`` to the ``tracker`` command's subparsers."""
    p = subparsers.add_parser("worker", help="the tracking worker process (scans in over ZeroMQ, results out)")
    add_arguments(p)
    p.set_defaults(func=_command)
    return p


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tracker.worker", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return _command(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
