"""The results file: tracked meshes of a session, in HDF5.

Layout (``format`` = ``"facetrack-results"``, ``format_version`` = 1), one row per
tracked 3D frame, in the order the results arrived (``frame_index`` increasing
for one worker; :func:`load_results` sorts by it):

=====================  =====================  ==============================================
dataset                shape, dtype           meaning
=====================  =====================  ==============================================
``/vertices``          (T, N, 3) float32      fine mesh, mm, camera frame (NaN: failed frame)
``/faces``             (F, 3) int32           fine mesh triangles (written with the first result)
``/coarse_vertices``   (T, Nc, 3) float32     the global model's coarse mesh, mm
``/frame_index``       (T,) int64             the 3D frame's set index (from the capture)
``/set_time``          (T,) float64           s, device clock, mean mid-exposure of the set
``/parameters``        (T, P) float64         global model parameters (attr ``parameter_names``)
``/rotation``          (T, 3, 3) float64      rigid pose, model -> camera
``/translation``       (T, 3) float64         mm
``/residual_rms_mm``   (T,) float64           fine mesh to scan, mm (NaN when untracked)
``/inlier_fraction``   (T,) float64
``/failed``            (T,) bool
``/recovered``         (T,) bool
``/latency_ms``        (T,) float64           newest camera frame of the set -> result received
``/track_ms``          (T,) float64           the worker's time for the frame
``/generation``        (T,) int32             which worker (0, then 1 after a restart, ...)
``/scan_crc32``        (T,) uint32            CRC-32 of the scan's xyz bytes as the worker got them
``/scan_ok``           (T,) bool              the decoder made a point cloud (False: the frame can't be tracked)
=====================  =====================  ==============================================

Attributes: ``format``, ``format_version``, ``parameter_names`` (JSON list),
``created`` (time.time()), ``complete`` (False until closed), ``session`` (JSON,
what the pipeline was asked to do). Rows are flushed every ``flush_every``
results, so a killed process leaves a file with every flushed row.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

__all__ = ["ResultsWriter", "TrackedResults", "load_results", "ResultsError", "RESULTS_FORMAT"]

RESULTS_FORMAT = "facetrack-results"
_SCALARS = (("frame_index", np.int64), ("set_time", np.float64), ("residual_rms_mm", np.float64),
            ("inlier_fraction", np.float64), ("failed", np.bool_), ("recovered", np.bool_),
            ("latency_ms", np.float64), ("track_ms", np.float64), ("generation", np.int32),
            ("scan_crc32", np.uint32), ("scan_ok", np.bool_))


class ResultsError(RuntimeError):
    """A results file that can't be written or read."""


class ResultsWriter:
    """Appends tracked frames to a results file (one thread).

    Parameters
    ----------
    path : str or Path, the .h5 file (made; its folder must exist and be writable)
    session : dict, JSON-able description kept in the attrs
    flush_every : int, rows between flushes
    """

    def __init__(self, path, session: dict | None = None, flush_every: int = 10):
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise ResultsError(f"results path {self.path}: the folder {self.path.parent} does not exist")
        try:
            self._file = h5py.File(self.path, "w")
        except OSError as exc:
            raise ResultsError(f"results path {self.path}: can't create it ({exc})") from exc
        self.flush_every = int(flush_every)
        self.n_frames = 0
        f = self._file
        f.attrs["format"] = RESULTS_FORMAT
        f.attrs["format_version"] = 1
        f.attrs["created"] = time.time()
        f.attrs["complete"] = False
        f.attrs["session"] = json.dumps(session or {}, default=str)
        f.attrs["parameter_names"] = "[]"
        for name, dt in _SCALARS:
            f.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dt, chunks=(256,))
        self._shapes: dict[str, tuple] = {}

    def _array(self, name: str, value: np.ndarray, dtype) -> None:
        f = self._file
        value = np.asarray(value, dtype=dtype)
        if name not in f:
            f.create_dataset(name, shape=(0, *value.shape), maxshape=(None, *value.shape), dtype=dtype,
                             chunks=(1, *value.shape))
            self._shapes[name] = value.shape
        ds = f[name]
        if value.shape != self._shapes[name]:
            raise ResultsError(f"{name}: expected rows of shape {self._shapes[name]}, got {value.shape}")
        ds.resize(self.n_frames + 1, axis=0)
        ds[self.n_frames] = value

    def write(self, meta: dict, arrays: dict, latency_ms: float) -> None:
        """Append one result message's content (see :mod:`rig.stream.wire`, kind ``result``)."""
        f = self._file
        if "faces" in arrays and "faces" not in f:
            f.create_dataset("faces", data=np.asarray(arrays["faces"], np.int32))
        if meta.get("parameter_names"):
            f.attrs["parameter_names"] = json.dumps(list(meta["parameter_names"]))
        fine = arrays.get("fine_vertices")
        if fine is None or len(fine) == 0:
            n = self._shapes.get("vertices", (0, 3))[0]
            if "vertices" not in self._shapes:
                raise ResultsError("a result without vertices came before any tracked frame; nothing to write")
            fine = np.full((n, 3), np.nan, np.float32)
        self._array("vertices", fine, np.float32)
        for name, dtype in (("coarse_vertices", np.float32), ("parameters", np.float64), ("rotation", np.float64),
                            ("translation", np.float64)):
            value = arrays.get(name)
            if value is None:
                if name not in self._shapes:
                    continue
                value = np.full(self._shapes[name], np.nan)
            self._array(name, value, dtype)
        row = {"frame_index": meta["set_index"], "set_time": meta.get("set_time"),
               "residual_rms_mm": meta.get("residual_rms_mm"), "inlier_fraction": meta.get("inlier_fraction"),
               "failed": meta.get("failed", True), "recovered": meta.get("recovered", False),
               "latency_ms": latency_ms, "track_ms": meta.get("worker_ms"), "generation": meta.get("generation", 0),
               "scan_crc32": meta.get("scan_crc32", 0), "scan_ok": meta.get("scan_ok", True)}
        for name, dt in _SCALARS:
            value = row[name]
            if value is None:
                value = math.nan if np.issubdtype(dt, np.floating) else 0
            ds = f[name]
            ds.resize(self.n_frames + 1, axis=0)
            ds[self.n_frames] = value
        self.n_frames += 1
        if self.n_frames % self.flush_every == 0:
            f.flush()

    def close(self) -> None:
        """Mark the file complete and close it."""
        if self._file.id.valid:
            self._file.attrs["complete"] = True
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


@dataclass(frozen=True, eq=False)
class TrackedResults:
    """A results file's content, sorted by ``frame_index`` (see the module's layout table)."""

    vertices: np.ndarray
    faces: np.ndarray
    frame_index: np.ndarray
    set_time: np.ndarray
    parameters: np.ndarray
    parameter_names: tuple
    residual_rms_mm: np.ndarray
    failed: np.ndarray
    latency_ms: np.ndarray
    track_ms: np.ndarray
    generation: np.ndarray
    scan_crc32: np.ndarray
    scan_ok: np.ndarray
    complete: bool
    session: dict


def load_results(path) -> TrackedResults:
    """Read a results file (all rows; the file of a killed process reads up to its last flush)."""
    path = Path(path)
    if not path.is_file():
        raise ResultsError(f"results file {path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ResultsError(f"results file {path}: not an HDF5 file ({exc})") from exc
    with f:
        if f.attrs.get("format") != RESULTS_FORMAT:
            raise ResultsError(f"results file {path}: expected format {RESULTS_FORMAT!r}, got {f.attrs.get('format')!r}")
        if int(f.attrs.get("format_version", -1)) != 1:
            raise ResultsError(f"results file {path}: expected format_version 1, got {f.attrs.get('format_version')}")
        n = f["frame_index"].shape[0]
        order = np.argsort(f["frame_index"][:n], kind="stable")

        def get(name, empty_shape=(0,), dtype=np.float64):
            if name not in f:
                return np.zeros(empty_shape, dtype)
            m = min(n, f[name].shape[0])
            return f[name][:m][order[order < m]]

        return TrackedResults(
            vertices=get("vertices", (0, 0, 3), np.float32), faces=f["faces"][:] if "faces" in f else np.zeros((0, 3), np.int32),
            frame_index=get("frame_index", dtype=np.int64), set_time=get("set_time"),
            parameters=get("parameters", (0, 0)), parameter_names=tuple(json.loads(f.attrs.get("parameter_names", "[]"))),
            residual_rms_mm=get("residual_rms_mm"), failed=get("failed", dtype=bool),
            latency_ms=get("latency_ms"), track_ms=get("track_ms"), generation=get("generation", dtype=np.int32),
            scan_crc32=get("scan_crc32", dtype=np.uint32), scan_ok=get("scan_ok", dtype=bool), complete=bool(f.attrs.get("complete", False)),
            session=json.loads(f.attrs.get("session", "{}")))
