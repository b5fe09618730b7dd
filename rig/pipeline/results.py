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
what the pipeline was asked to do).

Crash safety, as the recording's (:mod:`rig.record.recording`): the file is HDF5 1.10+ written in
SWMR mode, and rows go to it in blocks (every ``flush_every`` rows, and once the first row of a
block is ``flush_interval_s`` old), each block written and flushed at once; between two blocks the
file isn't touched. A writer killed at any moment, SIGKILL included, leaves a file that opens with
every row up to its last flush (:func:`load_results` reads it; other tools open it with
``h5py.File(path, "r", swmr=True)``). The file appears under its name only with its first block
(its layout, the mesh's size, is known with the first tracked frame); before that it is
``.NAME.PID.partial``. What a killed session didn't flush, ``rig replay`` of its recording rebuilds.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

__all__ = ["ResultsWriter", "TrackedResults", "load_results", "open_results", "ResultsError", "RESULTS_FORMAT"]

RESULTS_FORMAT = "facetrack-results"
_SCALARS = (("frame_index", np.int64), ("set_time", np.float64), ("residual_rms_mm", np.float64),
            ("inlier_fraction", np.float64), ("failed", np.bool_), ("recovered", np.bool_),
            ("latency_ms", np.float64), ("track_ms", np.float64), ("generation", np.int32),
            ("scan_crc32", np.uint32), ("scan_ok", np.bool_))
#: the per-frame arrays: dataset, the result message's array, dtype
_ARRAYS = (("vertices", "fine_vertices", np.float32), ("coarse_vertices", "coarse_vertices", np.float32),
           ("parameters", "parameters", np.float64), ("rotation", "rotation", np.float64),
           ("translation", "translation", np.float64))


class ResultsError(RuntimeError):
    """A results file that can't be written or read."""


def open_results(path) -> h5py.File:
    """Open a results file for reading, also one whose writer is still writing or was killed (SWMR).

    Raises OSError when it isn't a readable HDF5 file.
    """
    try:
        return h5py.File(path, "r", swmr=True, locking=False)
    except (OSError, ValueError):
        return h5py.File(path, "r", locking=False)


class ResultsWriter:
    """Appends tracked frames to a results file (one thread), in flushed blocks (see the module docstring).

    Parameters
    ----------
    path : str or Path, the .h5 file (made; its folder must exist and be writable; a file of that name
        is replaced)
    session : dict, JSON-able description kept in the attrs
    flush_every : int >= 1, rows per block
    flush_interval_s : float or None, s; a block is also written once its first row is this old (at the
        next :meth:`write` or :meth:`flush_if_due`)
    """

    def __init__(self, path, session: dict | None = None, flush_every: int = 10, *,
                 flush_interval_s: float | None = 1.0):
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise ResultsError(f"results path {self.path}: the folder {self.path.parent} does not exist")
        if isinstance(flush_every, bool) or not isinstance(flush_every, int) or flush_every < 1:
            raise ValueError(f"flush_every: expected an integer >= 1 (rows), got {flush_every!r}")
        if flush_interval_s is not None and not (flush_interval_s > 0 and math.isfinite(flush_interval_s)):
            raise ValueError(f"flush_interval_s: expected a positive time (s) or None, got {flush_interval_s}")
        if not os.access(self.path.parent, os.W_OK | os.X_OK):
            raise ResultsError(f"results path {self.path}: can't create it (no write permission in "
                               f"{self.path.parent})")
        try:  # what is under that name from now on is this session's
            self.path.unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise ResultsError(f"results path {self.path}: can't replace it ({exc.strerror or exc})") from exc
        self.flush_every = flush_every
        self.flush_interval_s = flush_interval_s
        self._partial = self.path.parent / f".{self.path.name}.{os.getpid()}.partial"
        self._session = json.dumps(session or {}, default=str)
        self._created = time.time()
        self._file: h5py.File | None = None
        self._rows: list[tuple[dict, dict]] = []  # the block being filled: (scalars, arrays) per row
        self._since = 0.0
        self._shapes: dict[str, tuple] | None = None  # the per-frame arrays' shapes, from the first tracked frame
        self._faces: np.ndarray | None = None
        self._parameter_names: list | None = None
        self._closed = False
        self.n_flushed = 0

    @property
    def n_frames(self) -> int:
        """Rows written so far (flushed or in the current block)."""
        return self.n_flushed + len(self._rows)

    def write(self, meta: dict, arrays: dict, latency_ms: float) -> None:
        """Append one result message's content (see :mod:`rig.stream.wire`, kind ``result``).

        Raises
        ------
        ResultsError
            The writer is closed, a frame's array has another shape than the first tracked frame's, or the
            file can't be written.
        """
        if self._closed:
            raise ResultsError(f"results path {self.path}: write() after close()")
        if "faces" in arrays and self._faces is None:
            self._faces = np.asarray(arrays["faces"], np.int32)
        if meta.get("parameter_names") and self._parameter_names is None:
            self._parameter_names = list(meta["parameter_names"])
        frame = {}
        for name, key, dtype in _ARRAYS:
            value = arrays.get(key)
            if value is not None and np.asarray(value).size:  # an untracked frame's arrays are empty
                frame[name] = np.asarray(value, dtype)
        if self._shapes is None and "vertices" in frame:
            self._shapes = {name: value.shape for name, value in frame.items()}
        elif self._shapes is not None:
            for name, value in frame.items():
                if value.shape != self._shapes.get(name, value.shape) or name not in self._shapes:
                    raise ResultsError(f"{name}: expected rows of shape {self._shapes.get(name)} (the first "
                                       f"tracked frame's), got {value.shape}")
        row = {"frame_index": meta["set_index"], "set_time": meta.get("set_time"),
               "residual_rms_mm": meta.get("residual_rms_mm"), "inlier_fraction": meta.get("inlier_fraction"),
               "failed": meta.get("failed", True), "recovered": meta.get("recovered", False),
               "latency_ms": latency_ms, "track_ms": meta.get("worker_ms"), "generation": meta.get("generation", 0),
               "scan_crc32": meta.get("scan_crc32", 0), "scan_ok": meta.get("scan_ok", True)}
        if not self._rows:
            self._since = time.monotonic()
        self._rows.append((row, frame))
        if len(self._rows) >= self.flush_every:
            self.flush()
        else:
            self.flush_if_due()

    def flush_if_due(self) -> None:
        """Write the current block if its first row is ``flush_interval_s`` old (call it now and then)."""
        if self._rows and self.flush_interval_s is not None and time.monotonic() - self._since >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Write the current block and flush the file: a crash after this keeps every row so far.

        Before the first tracked frame the file's layout isn't known: the rows wait (:meth:`close` writes
        them in any case).
        """
        if not self._rows:
            return
        if self._file is None:
            if self._shapes is None:
                return
            self._create()
        try:
            self._write_block()
            self._file.flush()
        except (OSError, RuntimeError, ValueError) as exc:
            raise ResultsError(f"results path {self.path}: writing failed ({exc}); the file keeps the "
                               f"{self.n_flushed} frames flushed before") from exc
        self.n_flushed += len(self._rows)
        self._rows.clear()

    def _create(self) -> None:
        """Make the file (as ``.NAME.PID.partial``), with every dataset, switch to SWMR, flush, give it its name."""
        shapes = self._shapes or {}
        try:
            f = h5py.File(self._partial, "w", libver="latest", locking=False)
        except OSError as exc:
            raise ResultsError(f"results path {self.path}: can't create it ({exc})") from exc
        try:
            a = f.attrs
            a["format"] = RESULTS_FORMAT
            a["format_version"] = 1
            a["created"] = self._created
            a["complete"] = False
            a["session"] = self._session
            # attributes can't grow in SWMR mode: the parameters' names come with the first tracked frame
            a["parameter_names"] = json.dumps(self._parameter_names or [])
            for name, dt in _SCALARS:
                f.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dt, chunks=(256,))
            for name, _, dt in _ARRAYS:
                if name in shapes:
                    f.create_dataset(name, shape=(0, *shapes[name]), maxshape=(None, *shapes[name]), dtype=dt,
                                     chunks=(1, *shapes[name]), fillvalue=np.nan)
            f.create_dataset("faces", data=self._faces if self._faces is not None else np.zeros((0, 3), np.int32))
            f.swmr_mode = True
            f.flush()
            os.replace(self._partial, self.path)
        except BaseException as exc:
            f.close()
            _remove(self._partial)
            if isinstance(exc, (OSError, RuntimeError, ValueError)):
                raise ResultsError(f"results path {self.path}: can't create it ({exc})") from exc
            raise
        self._file = f

    def _write_block(self) -> None:
        f, rows = self._file, self._rows
        a, z = self.n_flushed, self.n_flushed + len(rows)
        for name, dt in _SCALARS:
            fill = math.nan if np.issubdtype(dt, np.floating) else 0
            values = np.array([fill if r[name] is None else r[name] for r, _ in rows], dt)
            f[name].resize(z, axis=0)
            f[name][a:z] = values
        for name, shape in (self._shapes or {}).items():
            block = np.full((len(rows), *shape), np.nan, f[name].dtype)
            for k, (_, frame) in enumerate(rows):
                if name in frame:
                    block[k] = frame[name]
            f[name].resize(z, axis=0)
            f[name][a:z] = block

    def close(self) -> None:
        """Write the last block, mark the file complete and close it (a file with no frame is made too)."""
        if self._closed:
            return
        self._closed = True
        if self._file is None:
            self._create()
        try:
            if self._rows:
                self._write_block()
                self.n_flushed += len(self._rows)
                self._rows.clear()
            self._file.attrs["complete"] = True
            self._file.flush()
        except (OSError, RuntimeError, ValueError) as exc:
            raise ResultsError(f"results path {self.path}: closing failed ({exc}); the file keeps the "
                               f"{self.n_flushed} frames flushed before") from exc
        finally:
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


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
    """Read a results file (all rows; the file of a writer still writing, or killed, up to its last flush)."""
    path = Path(path)
    if not path.is_file():
        raise ResultsError(f"results file {path}: no such file")
    try:
        f = open_results(path)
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
