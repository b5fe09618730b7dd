"""Tracked results of a session and the downloads made from them.

The results file (``results.h5``, written by the pipeline's results sink)
holds, for the T tracked frames of a run:

=====================  ====================  ==========================================
dataset                shape, dtype          meaning
=====================  ====================  ==========================================
``/vertices``          (T, N, 3) float32     fine mesh, mm, camera frame; NaN rows: failed
``/faces``             (F, 3) int            the fine mesh's triangles (0-based)
``/frame_index``       (T,) int64            the 3D frame (set) index of each row
``/params``            (T, P) float64        global model parameters q (optional)
``/residual_rms``      (T,) float64          tracker residual, mm RMS (optional)
``/inlier_fraction``   (T,) float64          (optional)
``/failed``            (T,) bool             the frame could not be tracked (optional)
``/set_time``          (T,) float64          s, the set's capture time (optional; alias ``/time``)
``/markers``           (T, M, 3) float32     tracked marker positions, mm (optional)
``/marker_truth``      (T, M, 3) float32     true marker positions (simulation; optional)
=====================  ====================  ==========================================

attributes: ``format`` = "facetrack-results", ``format_version`` = 1,
``complete`` (False until the writer closed it), ``param_names`` and
``marker_names`` (JSON lists, or string datasets of the same names). The
aliases ``residual_rms_mm``, ``parameters`` and ``parameter_names`` are read
too (this is rig.pipeline.results' layout, plus the markers). Rows come out
sorted by ``frame_index``. A file whose writer was killed opens with the
frames flushed so far.

Downloads:

* ``meshes.h5``: the results file itself;
* ``meshes_obj.zip`` / ``meshes_ply.zip``: one ``frame_NNNNNN.obj`` (``.ply``)
  per tracked frame (failed frames left out) and ``manifest.json``;
* ``parameters.json`` / ``parameters.csv``: per frame, the frame index, time,
  residual, inlier fraction, failed flag and every parameter;
* ``markers.json`` / ``markers.csv``: per frame and marker, x, y, z (mm) and,
  where the truth is known, the 3D error (mm).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ResultsError", "Results", "read_results", "export_zip", "parameters_table", "parameters_json",
           "parameters_csv", "markers_json", "markers_csv", "EXPORTS"]

#: download name -> (media type, what it is)
EXPORTS = {
    "meshes.h5": ("application/x-hdf5", "the tracked meshes (HDF5, the results file itself)"),
    "meshes_obj.zip": ("application/zip", "one Wavefront OBJ per tracked frame, in a zip"),
    "meshes_ply.zip": ("application/zip", "one binary PLY per tracked frame, in a zip"),
    "parameters.json": ("application/json", "per-frame model parameters, residuals and flags (JSON)"),
    "parameters.csv": ("text/csv", "per-frame model parameters, residuals and flags (CSV)"),
    "markers.json": ("application/json", "tracked marker positions (and errors against the truth) (JSON)"),
    "markers.csv": ("text/csv", "tracked marker positions (and errors against the truth) (CSV)"),
}


class ResultsError(ValueError):
    """A results file that can't be read, or lacks what a download needs."""


def _names(f, key: str, alias: str | None, n: int, prefix: str) -> list[str]:
    for k in (key, alias):
        if k is None:
            continue
        if k in f.attrs:
            value = f.attrs[k]
            if isinstance(value, bytes):
                value = value.decode()
            names = json.loads(value) if isinstance(value, str) else [str(v) for v in value]
            if len(names) == n:
                return [str(x) for x in names]
        if k in f:
            names = [x.decode() if isinstance(x, bytes) else str(x) for x in f[k][()]]
            if len(names) == n:
                return names
    return [f"{prefix}{i}" for i in range(n)]


@dataclass(frozen=True)
class Results:
    """A results file, read.

    Attributes
    ----------
    vertices : (T, N, 3) float32, mm
    faces : (F, 3) int64
    frame_index : (T,) int64
    time : (T,) float64, s (NaN where unknown)
    params : (T, P) float64 (P may be 0)
    param_names : list of P str
    residual_rms_mm, inlier_fraction : (T,) float64 (NaN where unknown)
    failed : (T,) bool
    markers : (T, M, 3) float32 or None
    marker_truth : (T, M, 3) float32 or None
    marker_names : list of M str
    complete : bool or None
    """

    vertices: np.ndarray
    faces: np.ndarray
    frame_index: np.ndarray
    time: np.ndarray
    params: np.ndarray
    param_names: list
    residual_rms_mm: np.ndarray
    inlier_fraction: np.ndarray
    failed: np.ndarray
    markers: np.ndarray | None
    marker_truth: np.ndarray | None
    marker_names: list
    complete: bool | None

    @property
    def n_frames(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def marker_error_mm(self) -> np.ndarray | None:
        """(T, M) float64, mm: distance of the tracked markers to the truth (None without truth)."""
        if self.markers is None or self.marker_truth is None:
            return None
        return np.linalg.norm(self.markers.astype(np.float64) - self.marker_truth.astype(np.float64), axis=2)


def read_results(path: str | Path) -> Results:
    """Read a results file (see the module docstring). ResultsError names what is wrong."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise ResultsError(f"results {path.name}: no such file")
    try:
        try:  # also a file still being written, or whose writer was killed (written in SWMR mode)
            f = h5py.File(path, "r", swmr=True, locking=False)
        except (OSError, ValueError):
            f = h5py.File(path, "r", locking=False)
    except OSError as exc:
        raise ResultsError(f"results {path.name}: not a readable HDF5 file ({exc})") from exc
    with f:
        if "vertices" not in f or "faces" not in f:
            raise ResultsError(f"results {path.name}: expected /vertices and /faces datasets, got {sorted(f.keys())}")
        vertices = np.asarray(f["vertices"][()], np.float32)
        if vertices.ndim != 3 or vertices.shape[2] != 3:
            raise ResultsError(f"results {path.name}: /vertices: expected (T, N, 3), got {vertices.shape}")
        t = vertices.shape[0]
        faces = np.asarray(f["faces"][()], np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ResultsError(f"results {path.name}: /faces: expected (F, 3), got {faces.shape}")

        def series(*keys, dtype=np.float64, fill=math.nan):
            for k in keys:
                if k in f:
                    a = np.asarray(f[k][()], dtype)
                    return a[:t] if a.shape[0] >= t else np.concatenate([a, np.full((t - a.shape[0],) + a.shape[1:], fill, dtype)])
            return np.full(t, fill, dtype)

        frame_index = series("frame_index", dtype=np.int64, fill=-1)
        if "frame_index" not in f:
            frame_index = np.arange(t, dtype=np.int64)
        params = None
        for k in ("params", "parameters"):
            if k in f:
                params = np.asarray(f[k][()], np.float64).reshape(f[k].shape[0], -1)[:t]
        if params is None or params.shape[0] != t:
            params = np.zeros((t, 0)) if params is None else np.vstack(
                [params, np.full((t - params.shape[0], params.shape[1]), np.nan)])
        markers = np.asarray(f["markers"][()], np.float32)[:t] if "markers" in f else None
        truth = np.asarray(f["marker_truth"][()], np.float32)[:t] if "marker_truth" in f else None
        if markers is not None and (markers.ndim != 3 or markers.shape[2] != 3 or markers.shape[0] != t):
            raise ResultsError(f"results {path.name}: /markers: expected ({t}, M, 3), got {markers.shape}")
        if truth is not None and markers is not None and truth.shape != markers.shape:
            truth = None
        m = 0 if markers is None else markers.shape[1]
        complete = bool(f.attrs["complete"]) if "complete" in f.attrs else None
        order = np.argsort(frame_index, kind="stable")
        if not (order == np.arange(t)).all():
            vertices, frame_index, params = vertices[order], frame_index[order], params[order]
            markers = None if markers is None else markers[order]
            truth = None if truth is None else truth[order]
        else:
            order = slice(None)
        return Results(
            vertices=vertices, faces=faces, frame_index=frame_index, time=series("time", "set_time")[order],
            params=params, param_names=_names(f, "param_names", "parameter_names", params.shape[1], "q"),
            residual_rms_mm=series("residual_rms", "residual_rms_mm")[order],
            inlier_fraction=series("inlier_fraction")[order],
            failed=series("failed", dtype=bool, fill=False)[order] | ~np.isfinite(vertices).all(axis=(1, 2)),
            markers=markers, marker_truth=truth, marker_names=_names(f, "marker_names", None, m, "marker"),
            complete=complete)


def _number(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def export_zip(results: Results, fmt: str, out_path: Path) -> Path:
    """Write one mesh file per tracked frame (``fmt`` "obj" or "ply") into the zip ``out_path``.

    Written beside under a temporary name and renamed, so a failure leaves no half zip.
    """
    from tracker.model.meshfile import write_obj, write_ply

    if fmt not in ("obj", "ply"):
        raise ValueError(f"fmt: expected 'obj' or 'ply', got {fmt!r}")
    writer = write_obj if fmt == "obj" else write_ply
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out_path.stem}-", suffix=".zip.tmp", dir=out_path.parent)
    os.close(fd)
    try:
        with tempfile.TemporaryDirectory(dir=out_path.parent) as work, \
                zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
            files = []
            for k in range(results.n_frames):
                if results.failed[k]:
                    continue
                name = f"frame_{int(results.frame_index[k]):06d}.{fmt}"
                target = Path(work) / name
                writer(target, results.vertices[k], results.faces)
                zf.write(target, name)
                target.unlink()
                files.append({"file": name, "frame_index": int(results.frame_index[k]),
                              "residual_rms_mm": _number(results.residual_rms_mm[k])})
            manifest = {"format": fmt, "units": "mm, camera frame (OpenCV: x right, y down, z forward)",
                        "n_vertices": int(results.vertices.shape[1]), "n_faces": int(results.faces.shape[0]),
                        "frames": files,
                        "failed_frames": [int(i) for i in results.frame_index[results.failed]]}
            zf.writestr("manifest.json", json.dumps(manifest, indent=1))
        os.replace(tmp, out_path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return out_path


def parameters_table(results: Results) -> tuple[list[str], list[list]]:
    """Header and rows: frame_index, time_s, residual_rms_mm, inlier_fraction, failed, then each parameter."""
    header = ["frame_index", "time_s", "residual_rms_mm", "inlier_fraction", "failed", *results.param_names]
    rows = []
    for k in range(results.n_frames):
        rows.append([int(results.frame_index[k]), _number(results.time[k]), _number(results.residual_rms_mm[k]),
                     _number(results.inlier_fraction[k]), bool(results.failed[k]),
                     *[_number(v) for v in results.params[k]]])
    return header, rows


def parameters_json(results: Results) -> dict:
    header, rows = parameters_table(results)
    return {
        "parameter_names": list(results.param_names),
        "frame_index": [r[0] for r in rows],
        "time_s": [r[1] for r in rows],
        "residual_rms_mm": [r[2] for r in rows],
        "inlier_fraction": [r[3] for r in rows],
        "failed": [r[4] for r in rows],
        "parameters": [r[5:] for r in rows],
    }


def _csv(header, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(["" if v is None else (repr(v) if isinstance(v, float) else v) for v in r])
    return buf.getvalue()


def parameters_csv(results: Results) -> str:
    return _csv(*parameters_table(results))


def _require_markers(results: Results) -> None:
    if results.markers is None:
        raise ResultsError("results: no tracked markers in this session's results (/markers absent)")


def markers_json(results: Results) -> dict:
    _require_markers(results)
    err = results.marker_error_mm
    out = {
        "marker_names": list(results.marker_names),
        "units": "mm, camera frame",
        "frame_index": [int(i) for i in results.frame_index],
        "positions": [[[_number(c) for c in p] for p in frame] for frame in results.markers.astype(np.float64)],
        "error_mm": None if err is None else [[_number(e) for e in frame] for frame in err],
    }
    if err is not None:
        out["rms_error_mm"] = {n: _number(float(np.sqrt(np.nanmean(err[:, j] ** 2)))) if np.isfinite(err[:, j]).any()
                               else None for j, n in enumerate(results.marker_names)}
    return out


def markers_csv(results: Results) -> str:
    _require_markers(results)
    err = results.marker_error_mm
    header = ["frame_index", "marker", "x_mm", "y_mm", "z_mm"] + ([] if err is None else ["error_mm"])
    rows = []
    for k in range(results.n_frames):
        for j, name in enumerate(results.marker_names):
            p = results.markers[k, j].astype(np.float64)
            row = [int(results.frame_index[k]), name, *[_number(c) for c in p]]
            if err is not None:
                row.append(_number(err[k, j]))
            rows.append(row)
    return _csv(header, rows)
