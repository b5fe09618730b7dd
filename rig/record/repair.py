"""``rig recording repair``: a recording that any HDF5 tool opens, with every frame that can be read
(a truncated file rewritten with its whole frames, a killed recorder's write flag cleared)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import h5py
import numpy as np

from rig.record.errors import RecordingError
from rig.record.recording import Recording, _create_datasets, _reason, _remove, _utc_now
from rig.record.superblock import clear_write_flag

__all__ = ["RepairResult", "repair_recording"]


class RepairResult(NamedTuple):
    """What :func:`repair_recording` did.

    Attributes
    ----------
    path : Path, the good recording
    action : str, "rewritten" (a truncated file, rewritten with its whole frames), "flag_cleared" (a killed
        recorder's open-for-writing flag cleared) or "nothing" (it was good)
    n_frames : int, frames the good recording holds
    n_lost : int, frames that were cut off (0 unless rewritten)
    """

    path: Path
    action: str
    n_frames: int
    n_lost: int

    def describe(self) -> str:
        if self.action == "rewritten":
            return (f"{self.path}: rewritten with its {self.n_frames} whole frames ({self.n_lost} were cut off "
                    "with the missing part of the file)")
        if self.action == "flag_cleared":
            return f"{self.path}: cleared the open-for-writing flag a killed recorder left"
        return f"{self.path}: nothing to repair"


def repair_recording(path: str | os.PathLike, out: str | os.PathLike | None = None) -> RepairResult:
    """Make a recording that any HDF5 tool opens, keeping every frame that can be read.

    A truncated file (shorter than its superblock says) is rewritten with its whole frames, its header
    (pattern specification, calibration, settings, times) and ``complete`` False, plus an attribute
    ``repaired`` saying what was cut; a killed recorder's file gets its write flag cleared
    (:func:`clear_write_flag`). Only for a file no process is writing.

    Parameters
    ----------
    path : the recording.
    out : where to write the repaired recording; default ``path`` itself (a truncated file is rewritten
        next to it and then replaces it, so a failure leaves it as it was).

    Raises
    ------
    RecordingError
        The file can't be read or the repaired one written (disk full: nothing is left behind).
    """
    path = Path(path)
    target = path if out is None else Path(out)
    with Recording.open(path) as rec:
        if not rec.truncated:
            if target != path:
                if target.exists():
                    raise RecordingError(f"recording {target}: already exists, not overwriting it")
                import shutil  # noqa: PLC0415

                shutil.copyfile(path, target)
            cleared = clear_write_flag(target)
            return RepairResult(target, "flag_cleared" if cleared else "nothing", rec.n_frames, 0)
        if target != path and target.exists():
            raise RecordingError(f"recording {target}: already exists, not overwriting it")
        tmp = target.parent / f".{target.name}.{os.getpid()}.repair.partial"
        try:
            _rewrite(rec, tmp)
            os.replace(tmp, target)
        except (OSError, RuntimeError) as exc:
            _remove(tmp)
            raise RecordingError(f"recording {path}: can't write the repaired recording {target} "
                                 f"({_reason(exc)}); {path} is unchanged") from exc
        except BaseException:
            _remove(tmp)
            raise
        return RepairResult(target, "rewritten", rec.n_frames, rec.n_frames_written - rec.n_frames)


def _rewrite(rec: Recording, dest: Path, block: int = 32) -> None:
    """Write ``rec``'s readable frames and header to a new recording file ``dest``."""
    n = rec.n_frames
    with h5py.File(dest, "w", libver="latest") as f:
        frames, meta = _create_datasets(f, rec.image_shape, rec.frames.dtype, n)
        for a in range(0, n, block):
            z = min(a + block, n)
            frames[a:z] = rec.frames[a:z]
        for name, ds in rec._datasets.items():
            meta[name][:] = ds[:n]
        src = rec._file.attrs
        for key in ("format", "format_version", "pattern_spec", "calibration", "rig_settings", "created", "closed"):
            if key in src:
                f.attrs[key] = src[key]
        f.attrs["complete"] = False
        f.attrs["n_frames"] = np.int64(n)
        f.attrs["repaired"] = (f"{_utc_now()}: the file was truncated ({rec.file_size} of {rec.expected_size} "
                               f"bytes); kept its {n} whole frames of {rec.n_frames_written}")
        f.flush()
    fd = os.open(dest, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
