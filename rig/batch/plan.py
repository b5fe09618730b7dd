"""What a batch will do: the recordings, where their results go, and which are up to date already.

All of it runs where the batch is started (the command, the notebook), before a
task is submitted; it reads file names, modification times and the results files'
attributes, never a recording's frames.

Up to date (skipped, unless ``force``): the results file exists under its final
name (a batch renames it there only once complete), says ``complete``, is newer
than the recording and than the calibration file given, and was made with the
same calibration (the recording's own, or that file) and the same first-frame
landmarks.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from rig.batch.task import AUTO, SUMMARY_ATTR, MIN_LANDMARKS, RecordingSummary

__all__ = ["BatchError", "BatchItem", "BatchPlan", "find_recordings", "plan_batch", "plan_items", "up_to_date",
           "load_landmarks", "RECORDING_SUFFIXES"]

#: file names a folder given to the batch is searched for (recursively)
RECORDING_SUFFIXES = (".h5", ".hdf5")


class BatchError(ValueError):
    """A batch that can't be planned (inputs, output folder, calibration, landmarks); the message names which."""


@dataclass(frozen=True)
class BatchItem:
    """One recording and the results file it is tracked into."""

    recording: Path
    results: Path


@dataclass(frozen=True)
class BatchPlan:
    """A planned batch.

    Attributes
    ----------
    to_run : the items to track, largest recording first (the longest tasks start first)
    up_to_date : summaries (``status`` "skipped") of the recordings whose results are up to date
    summary_dir : Path, where ``summary.json`` and ``summary.csv`` go
    calibration : Path or None, the calibration file to decode with instead of each recording's own
    landmarks : dict, "auto" or None, iBUG number -> [x, y, z] mm for every recording's first frame ("auto":
        the tracker finds the face; None: each recording's simulated subject, or found on a real rig's)
    order : the recordings in the order given (the summary's order)
    """

    to_run: tuple[BatchItem, ...]
    up_to_date: tuple[RecordingSummary, ...]
    summary_dir: Path
    calibration: Path | None = None
    landmarks: dict | str | None = None
    order: tuple[Path, ...] = field(default=())

    @property
    def n_recordings(self) -> int:
        return len(self.to_run) + len(self.up_to_date)


def load_landmarks(landmarks) -> dict | str | None:
    """The batch's ``landmarks`` argument as a mapping, "auto", or None (each recording's simulated subject).

    ``landmarks`` is None, a mapping iBUG number -> [x, y, z] mm, the path of such a JSON file, or "auto"
    (the tracker finds the face in each recording's scans, :mod:`tracker.registration.autoinit`; a
    recording of a real rig without landmarks is tracked so anyway).

    Raises
    ------
    BatchError
        A file that can't be used, or too few landmarks.
    """
    if landmarks is None:
        return None
    if isinstance(landmarks, Mapping):
        out = {int(k): [float(c) for c in v] for k, v in landmarks.items()}
    elif str(landmarks) == AUTO:
        return AUTO
    else:
        from tracker.landmarks_file import read_landmarks

        try:
            out = read_landmarks(landmarks)
        except ValueError as exc:
            raise BatchError(str(exc)) from exc
    if len(out) < MIN_LANDMARKS:
        where = "" if isinstance(landmarks, Mapping) else f" {landmarks}"
        raise BatchError(f"landmarks{where}: expected at least {MIN_LANDMARKS} landmarks for the tracker's first "
                         f"fit, got {len(out)}")
    return out


def find_recordings(inputs: Iterable[str | os.PathLike], exclude: str | os.PathLike | None = None
                    ) -> list[tuple[Path, Path]]:
    """The recordings of ``inputs`` with the name each one's results take, in the order given.

    A file is itself (its results: its file name); a folder stands for the recordings under it
    (``*.h5``, ``*.hdf5``, recursively, sorted; hidden files and anything under ``exclude`` left out),
    their results named by their path relative to it.

    Returns
    -------
    list of (recording, relative results name)

    Raises
    ------
    BatchError
        An input that doesn't exist, or a folder without recordings.
    """
    found = []
    exclude = None if exclude is None else Path(exclude).resolve()
    for given in inputs:
        path = Path(given)
        if path.is_file():
            found.append((path, Path(path.name)))
        elif path.is_dir():
            under = sorted(p for p in path.rglob("*") if p.suffix.lower() in RECORDING_SUFFIXES and p.is_file()
                           and not any(part.startswith(".") for part in p.relative_to(path).parts)
                           and (exclude is None or exclude not in p.resolve().parents))
            if not under:
                raise BatchError(f"recordings: the folder {path} holds no recording (*.h5) outside the output folder")
            found.extend((p, p.relative_to(path)) for p in under)
        else:
            raise BatchError(f"recordings: {path}: no such file or folder")
    if not found:
        raise BatchError("recordings: expected at least one recording file or folder, got none")
    return found


def _check_calibration(calibration) -> Path | None:
    if calibration is None:
        return None
    from rig.calibration import CalibrationError, load_calibration

    path = Path(calibration)
    try:
        load_calibration(path)
    except CalibrationError as exc:
        raise BatchError(f"calibration: {exc}") from exc
    return path.resolve()


def plan_batch(inputs: Iterable[str | os.PathLike], out: str | os.PathLike, *, calibration=None, landmarks=None,
               force: bool = False) -> BatchPlan:
    """Plan ``rig batch INPUTS --out OUT``: each recording's results under ``OUT`` (made if missing).

    Parameters
    ----------
    inputs : recording files and folders of recordings (see :func:`find_recordings`)
    out : the output folder: results ``OUT/<name>.h5`` (a folder's recordings keep their sub-folders), and
        ``summary.json`` / ``summary.csv``
    calibration : path of a calibration file to decode every recording with, or None (each one's own)
    landmarks : None, a mapping or a JSON file of the first frame's landmarks, or "auto" (see
        :func:`load_landmarks`)
    force : track every recording, also those whose results are up to date

    Raises
    ------
    BatchError
        Inputs, output folder, calibration or landmarks that can't be used; two recordings whose results
        would take the same name.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise BatchError(f"--out {out}: exists and is not a folder")
    found = find_recordings(inputs, exclude=out)
    items = [BatchItem(rec, out / rel.with_suffix(".h5")) for rec, rel in found]
    return plan_items(items, out, calibration=calibration, landmarks=landmarks, force=force)


def plan_items(items: Sequence[BatchItem], summary_dir: str | os.PathLike, *, calibration=None, landmarks=None,
               force: bool = False) -> BatchPlan:
    """Plan a batch of explicit (recording, results) pairs (the service's: each session's own results file).

    Parameters and errors as :func:`plan_batch`; ``summary_dir`` gets the summary files.
    """
    summary_dir = Path(summary_dir)
    lm = load_landmarks(landmarks)
    cal = _check_calibration(calibration)
    seen: dict[Path, Path] = {}
    recordings = {Path(i.recording).resolve() for i in items}
    for item in items:
        key = Path(item.results).resolve()
        if key in recordings:
            raise BatchError(f"results {item.results}: that is a recording of the batch; choose another --out")
        if key in seen:
            raise BatchError(f"results {item.results}: both {seen[key]} and {item.recording} would be tracked into "
                             "it; give their folder instead (the results keep the sub-folders)")
        seen[key] = Path(item.recording)
    try:
        summary_dir.mkdir(parents=True, exist_ok=True)
        for item in items:
            Path(item.results).parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BatchError(f"--out {summary_dir}: can't create it ({exc.strerror or exc})") from exc
    to_run, skipped = [], []
    for item in items:
        done = None if force else up_to_date(item, cal, lm)
        if done is None:
            to_run.append(item)
        else:
            skipped.append(done)
    to_run.sort(key=lambda i: -_size(i.recording))
    return BatchPlan(tuple(to_run), tuple(skipped), summary_dir, cal, lm, tuple(Path(i.recording) for i in items))


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def _mtime(path: Path) -> int | None:
    try:
        return path.stat().st_mtime_ns
    except OSError:
        return None


def up_to_date(item: BatchItem, calibration: Path | None = None, landmarks: Mapping | str | None = None
               ) -> RecordingSummary | None:
    """The summary (``status`` "skipped") of an item whose results are up to date, else None.

    Up to date: the results file is complete, newer than the recording and than ``calibration``, and made
    with that calibration (None: the recording's own) and those landmarks (None: the simulated subject's,
    "auto": found by the tracker).
    """
    results, recording = Path(item.results), Path(item.recording)
    t_results, t_recording = _mtime(results), _mtime(recording)
    if t_results is None or t_recording is None or t_results <= t_recording:
        return None
    if calibration is not None and (_mtime(calibration) is None or t_results <= _mtime(calibration)):
        return None
    attrs = _results_attrs(results)
    if attrs is None or not attrs["complete"]:
        return None
    session = attrs["session"]
    made_with = session.get("calibration")
    if (None if made_with is None else str(made_with)) != (None if calibration is None else str(calibration)):
        return None
    want = landmarks if landmarks is None or landmarks == AUTO else \
        {str(k): [float(c) for c in v] for k, v in landmarks.items()}
    had = session.get("landmarks_given")
    if want != had:
        return None
    stored = attrs["summary"]
    base = dict(stored) if stored else attrs["figures"]
    base.update(recording=str(recording), results=str(results), status="skipped", seconds=0.0, cpu_seconds=0.0,
                decode_seconds=0.0, track_seconds=0.0, decode_cpu_seconds=0.0, track_cpu_seconds=0.0, worker="",
                error=None)
    return RecordingSummary.from_dict(base)


def _results_attrs(path: Path) -> dict | None:
    """A results file's completeness, session, stored batch summary and figures (None: not a readable one)."""
    import h5py
    import numpy as np

    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != "facetrack-results":
                return None
            session = json.loads(f.attrs.get("session", "{}"))
            summary = json.loads(f.attrs[SUMMARY_ATTR]) if SUMMARY_ATTR in f.attrs else None
            figures = None
            if summary is None:
                failed = f["failed"][()] if "failed" in f else np.zeros(0, bool)
                rms = f["residual_rms_mm"][()] if "residual_rms_mm" in f else np.zeros(0)
                good = rms[~failed]
                good = good[np.isfinite(good)]
                figures = {"frames": int(failed.size), "frames_tracked": int((~failed).sum()),
                           "frames_failed": int(failed.sum()),
                           "residual_rms_mm_median": float(np.median(good)) if good.size else None}
            return {"complete": bool(f.attrs.get("complete", False)), "session": session, "summary": summary,
                    "figures": figures}
    except (OSError, KeyError, ValueError, TypeError):
        return None
