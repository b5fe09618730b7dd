"""A fake controller for the service tests: known frames, known meshes, real files.

Each run of :class:`FakeController` ticks ``rate_hz`` times a second in a
thread. A live run writes a small raw recording (rig.record's layout); a
tracking or replay run writes the results file in the layout of
rig.service.results with meshes of :func:`surface` (a face-sized bumpy
ellipsoid cap at 800 mm whose "cheeks" rise with the frame number), so the
tests know every value a download must contain. It sends previews, clouds
and meshes to the live sink like the real pipeline.
"""

from __future__ import annotations

import json
import threading
import time

import h5py
import numpy as np

from rig.service.controller import ControllerError, Job, JobKind, RecordingUnreadable, RunStatus

GRID = (24, 32)  # rows, cols of the fake mesh
FRAME_SHAPE = (48, 64)  # camera frames of the fake recording
MARKER_VERTICES = np.array([5, 100, 400, 700])
MARKER_NAMES = ["mouth_corner_left", "upper_mouth", "cheek_left", "nose_tip"]
MARKER_OFFSET_MM = np.array([0.3, -0.4, 0.0])  # truth = tracked + offset: error 0.5 mm
PARAM_NAMES = ["smile", "jaw", "brow"]


def faces() -> np.ndarray:
    """(F, 3) int64: two triangles per grid cell."""
    r, c = GRID
    idx = np.arange(r * c).reshape(r, c)
    a, b, d, e = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return np.concatenate([np.stack([a, d, b], 1), np.stack([b, d, e], 1)]).astype(np.int64)


def surface(k: int) -> np.ndarray:
    """(N, 3) float32, mm: the fake tracked mesh of frame ``k``."""
    r, c = GRID
    y, x = np.meshgrid(np.linspace(-90, 90, r), np.linspace(-70, 70, c), indexing="ij")
    z = 800 - 60 * np.sqrt(np.clip(1 - (x / 80) ** 2 - (y / 100) ** 2, 0, 1))
    z = z - 25 * np.exp(-(x**2 + (y + 10) ** 2) / 200)  # nose
    z = z - (1 + np.sin(0.2 * k)) * 4 * np.exp(-((np.abs(x) - 35) ** 2 + (y - 30) ** 2) / 300)  # cheeks
    return np.stack([x, y, z], axis=-1).reshape(-1, 3).astype(np.float32)


def params(k: int) -> np.ndarray:
    return np.array([k * 0.5, np.sin(0.2 * k), -1.0 * k], np.float64)


def residual(k: int) -> float:
    return 0.1 + 0.001 * k


def camera_frame(k: int) -> np.ndarray:
    """(H, W) uint8: a fake fringe image, unique per frame (its first pixel is k % 256)."""
    h, w = FRAME_SHAPE
    u = np.arange(w)[None, :] + 0 * np.arange(h)[:, None]
    image = (127 + 100 * np.cos(2 * np.pi * u / 12 + 2 * np.pi * k / 3)).astype(np.uint8)
    image[0, 0] = k % 256
    return image


class FakeRun:
    """One fake run; with a ``drain`` event, a stopped run goes on (as a live run drains what it captured)
    until that event is set."""

    def __init__(self, job: Job, sink, rate_hz: float, fail_after: int | None = None,
                 drain: threading.Event | None = None):
        self.job = job
        self.sink = sink
        self.rate_hz = rate_hz
        self.fail_after = fail_after
        self.drain = drain
        self._stop = threading.Event()
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._status = RunStatus(running=True)
        self.t0 = time.monotonic()
        self._n_replay = None
        if job.kind is JobKind.replay:
            with h5py.File(job.source_recording, "r", locking=False) as f:
                self._n_replay = int(f["frames"].shape[0])
        elif job.kind is JobKind.batch:  # one tick per recording of the batch
            self._n_replay = len(job.batch)
        self._thread = threading.Thread(target=self._loop, name=f"fake-run-{job.session}", daemon=True)
        self._thread.start()

    # the Run protocol
    def stop(self) -> None:
        self._stop.set()

    def wait(self, timeout_s=None) -> bool:
        return self._done.wait(timeout_s)

    def done(self) -> bool:
        return self._done.is_set()

    def status(self) -> RunStatus:
        with self._lock:
            return self._status

    def _open(self):
        rec = res = None
        if self.job.recording_path is not None:
            rec = h5py.File(self.job.recording_path, "w")
            h, w = FRAME_SHAPE
            rec.create_dataset("frames", (0, h, w), np.uint8, maxshape=(None, h, w), chunks=(1, h, w))
            rec.create_dataset("trigger_index", (0,), np.int64, maxshape=(None,))
            rec.create_dataset("timestamp", (0,), np.float64, maxshape=(None,))
            rec.attrs.update(format="facetrack-recording", format_version=1, complete=False)
        if self.job.results_path is not None:
            res = h5py.File(self.job.results_path, "w")
            n = GRID[0] * GRID[1]
            res.create_dataset("faces", data=faces())
            res.create_dataset("vertices", (0, n, 3), np.float32, maxshape=(None, n, 3), chunks=(1, n, 3))
            for name, shape, dt in (("frame_index", (), np.int64), ("residual_rms", (), np.float64),
                                    ("inlier_fraction", (), np.float64), ("time", (), np.float64),
                                    ("params", (3,), np.float64), ("markers", (4, 3), np.float32),
                                    ("marker_truth", (4, 3), np.float32)):
                res.create_dataset(name, (0, *shape), dt, maxshape=(None, *shape))
            res.attrs.update(format="facetrack-results", format_version=1, complete=False,
                             param_names=json.dumps(PARAM_NAMES), marker_names=json.dumps(MARKER_NAMES))
        return rec, res

    @staticmethod
    def _append(f, name, value):
        d = f[name]
        d.resize(d.shape[0] + 1, axis=0)
        d[-1] = value

    def _loop(self):
        error = None
        rec = res = None
        k = 0
        try:
            rec, res = self._open()
            if res is not None:
                self.sink.topology(faces())
            while not self._stop.is_set() or (self.drain is not None and not self.drain.is_set()):
                if self.job.duration_s is not None and time.monotonic() - self.t0 >= self.job.duration_s:
                    break
                if self._n_replay is not None and k >= self._n_replay:
                    break
                if self.fail_after is not None and k >= self.fail_after:
                    raise RuntimeError("the fake camera stopped answering")
                if rec is not None:
                    self._append(rec, "frames", camera_frame(k))
                    self._append(rec, "trigger_index", k)
                    self._append(rec, "timestamp", k / self.rate_hz)
                    rec.flush()
                v = surface(k)
                if res is not None:
                    self._append(res, "vertices", v)
                    self._append(res, "frame_index", k)
                    self._append(res, "residual_rms", residual(k))
                    self._append(res, "inlier_fraction", 0.95)
                    self._append(res, "time", k / self.rate_hz)
                    self._append(res, "params", params(k))
                    self._append(res, "markers", v[MARKER_VERTICES])
                    self._append(res, "marker_truth", v[MARKER_VERTICES] + MARKER_OFFSET_MM)
                    res.flush()
                self.sink.preview(k, np.tile(camera_frame(k), (4, 4)).astype(np.float32))
                if self.sink.wants("cloud"):
                    self.sink.cloud(k, surface(k) - np.float32([0, 0, 0.5]))  # the scan 0.5 mm in front
                if res is not None:
                    self.sink.mesh(k, v, residual(k), 0.95, 12.0)
                k += 1
                elapsed = time.monotonic() - self.t0
                tracked = k if res is not None else 0
                with self._lock:
                    self._status = RunStatus(
                        running=True, elapsed_s=elapsed, frames=3 * k, recorded_frames=k if rec is not None else 0,
                        scans=k, tracked=tracked, fps=tracked / max(elapsed, 1e-3), capture_fps=k / max(elapsed, 1e-3),
                        latency_p50_ms=12.0 if tracked else None, latency_p99_ms=20.0 if tracked else None,
                        residual_rms_mm=residual(k - 1) if tracked else None,
                        inlier_fraction=0.95 if tracked else None,
                        batch_recordings=len(self.job.batch), batch_done=k if self.job.batch else 0)
                time.sleep(1.0 / self.rate_hz)
        except Exception as exc:  # the run's error is its status, as the real pipeline reports it
            error = f"{type(exc).__name__}: {exc}"
        finally:
            for f in (rec, res):
                if f is not None:
                    f.attrs["complete"] = error is None
                    f.close()
            with self._lock:
                self._status = RunStatus(**{**self._status.as_dict(), "running": False, "error": error})
            self._done.set()


class FakeController:
    """The Controller protocol with fake runs (``rate_hz`` frames a second)."""

    description = "fake controller (tests)"

    def __init__(self, rate_hz: float = 20.0, fail_after: int | None = None, refuse: str | None = None,
                 slow_stop: bool = False):
        self.rate_hz = rate_hz
        self.fail_after = fail_after
        self.refuse = refuse
        #: with ``slow_stop``, a stopped run ends only once this is set (``finish_stops()``)
        self.drained = threading.Event() if slow_stop else None
        self.jobs: list[Job] = []
        self.runs: list[FakeRun] = []
        self.closed = False

    def start(self, job: Job, sink) -> FakeRun:
        if self.refuse:
            raise ControllerError(self.refuse)
        self.jobs.append(job)
        run = FakeRun(job, sink, self.rate_hz, self.fail_after, drain=self.drained)
        self.runs.append(run)
        return run

    def check_recording(self, path) -> None:
        """A fake recording opens and has its frames (the fake's own layout, not rig.record's)."""
        try:
            with h5py.File(path, "r", locking=False) as f:
                n = int(f["frames"].shape[0])
        except (OSError, KeyError) as exc:
            raise RecordingUnreadable(f"recording {path}: not a readable HDF5 file ({exc})") from exc
        if n == 0:
            raise RecordingUnreadable(f"recording {path}: holds no frame")

    def finish_stops(self) -> None:
        """Let the stopped runs of a ``slow_stop`` controller end."""
        if self.drained is not None:
            self.drained.set()

    def close(self) -> None:
        self.finish_stops()
        for run in self.runs:
            run.stop()
        for run in self.runs:
            run.wait(10)
        self.closed = True
