"""Recordings of the raw fringe stream: HDF5 files written by :class:`Recorder`, read by :class:`Recording`.

Layout (format ``facetrack-recording``, version 1)
--------------------------------------------------
One HDF5 file (HDF5 1.10+ format, written in SWMR mode) holding every camera
frame, in the order the camera delivered them::

    /frames          (T, H, W) uint8 (or uint16), DN; chunks of one frame, no compression
    /trigger_index   (T,) int64, the camera's trigger count (rig.devices.Frame.trigger_index)
    /timestamp       (T,) float64, s, exposure start on the device's clock
    /host_time       (T,) float64, s, time.time() when the frame reached the host (NaN: imported)
    /pattern_index   (T,) int64, pattern shown, as the backend reported it (-1: unknown)
    /exposure_us     (T,) float64, µs

and, as attributes of the root group::

    format           "facetrack-recording"
    format_version   1
    pattern_spec     JSON of rig.patterns.PatternSpec
    calibration      the calibration file's text (OpenCV FileStorage YAML, shared/DESIGN.md)
    rig_settings     JSON object: the projector's PatternSequence, the CameraSettings, device
                     names, capture mode, and whatever else the recorder was given
    created          ISO 8601 UTC time the recording was opened
    closed           ISO 8601 UTC time it was closed (blank until then)
    complete         False until Recorder.close(); stays False if the writer died or failed
    n_frames         frames in the file at close (-1 until then)

Frames are grouped into phase-shift sets by ``trigger_index`` (pattern
``trigger_index % n_patterns``, see :mod:`rig.capture.assembler`), not by
their row in the file; a gap in ``trigger_index`` is a frame the camera lost.

Crash safety: the recorder writes frames in blocks and flushes the file after
each block (every ``flush_every`` frames, and at least every
``flush_interval_s``). A recorder killed at any moment, SIGKILL included,
leaves a file that opens with every frame up to its last flush. Such a file
still carries HDF5's "open for writing" flag: :meth:`Recording.open` reads it
(in SWMR mode), as does ``h5py.File(path, "r", swmr=True)``;
:func:`clear_write_flag` (``rig recording repair FILE``, like ``h5clear -s``)
clears the flag for other tools. The file only appears under its name once
its header is written; before that it lives as ``.NAME.PID.partial``.

A file cut short (a copy that ran out of space, an interrupted transfer) is
told from a complete one by its size: HDF5's superblock records where the
file ends, and :meth:`Recording.open` compares the two before HDF5 reads
anything else (HDF5's own check is skipped in SWMR mode, where missing
frames read as zeros and missing metadata makes a read wait for ever). A
truncated recording opens with ``truncated`` True and only its whole frames
(those whose image and per-frame values lie inside the file);
:func:`replay_frames` refuses it, and :func:`repair_recording`
(``rig recording repair FILE``) rewrites it as a good file of those frames.

A full disk never reaches HDF5 in the middle of a write: space for each block
is reserved (``posix_fallocate``) before it is written, and when it can't be,
the recorder closes the file with what was flushed (``complete`` False) and
raises :class:`RecordingError`. The reserve left beyond the data is trimmed
at close.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from rig.calibration import Calibration, CalibrationError, load_calibration, save_calibration
from rig.devices import Frame
from rig.patterns import PatternSpec
from rig.record.errors import RecordingError, RecordingFormatError
from rig.record.superblock import (Superblock, _PaddedFile, _superblock_damage, _superblock_eoa, _truncated_text,
                                   _truncation, check_not_truncated, clear_write_flag, read_superblock)

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "RecordingError",
    "RecordingFormatError",
    "Recorder",
    "Recording",
    "calibration_text",
    "calibration_from_text",
    "clear_write_flag",
    "check_not_truncated",
    "Superblock",
    "read_superblock",
]

FORMAT = "facetrack-recording"
FORMAT_VERSION = 1

_PER_FRAME = (("trigger_index", np.int64), ("timestamp", np.float64), ("host_time", np.float64),
              ("pattern_index", np.int64), ("exposure_us", np.float64))
_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
_RESERVE_MARGIN = 1 << 20  # bytes kept free beyond the next block: the metadata of a flush and of close


def _utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def calibration_text(calibration: Calibration) -> str:
    """The calibration file (OpenCV FileStorage YAML) as text."""
    if not isinstance(calibration, Calibration):
        raise TypeError(f"calibration: expected a Calibration, got {type(calibration).__name__}")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "calibration.yaml"
        save_calibration(calibration, path)
        return path.read_text()


def calibration_from_text(text: str) -> Calibration:
    """Inverse of :func:`calibration_text`."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "calibration.yaml"
        path.write_text(text)
        return load_calibration(path)


class Recorder:
    """Write the raw fringe stream to an HDF5 recording (layout in the module docstring).

    Parameters
    ----------
    path : file to write; its folder must exist. An existing file is an error unless ``overwrite``.
    calibration : Calibration of the rig; frames must be of its camera size.
    spec : PatternSpec the projector shows.
    settings : dict, JSON-ready, the rig's settings (``CaptureLoop.settings()``, anything else).
    flush_every : int >= 1, frames per block: each block is written and flushed at once.
    flush_interval_s : float or None, s; a block is also flushed once its first frame is this old.
    overwrite : replace an existing file.
    dtype : uint8 (default) or uint16, the frames' dtype.

    Raises
    ------
    RecordingError
        The file can't be created (no such folder, not writable, a folder of that name, exists)
        or the disk has no room for its header and first block.

    Notes
    -----
    One thread writes. :meth:`write` copies the frame into the current block; writing and
    flushing the block happens in the :meth:`write` that fills it.
    """

    def __init__(self, path: str | os.PathLike, calibration: Calibration, spec: PatternSpec,
                 settings: dict | None = None, flush_every: int = 30, *, flush_interval_s: float | None = 1.0,
                 overwrite: bool = False, dtype=np.uint8):
        path = Path(path)
        if not isinstance(calibration, Calibration):
            raise TypeError(f"calibration: expected a Calibration, got {type(calibration).__name__}")
        if not isinstance(spec, PatternSpec):
            raise TypeError(f"spec: expected a PatternSpec, got {type(spec).__name__}")
        if isinstance(flush_every, bool) or not isinstance(flush_every, int) or flush_every < 1:
            raise ValueError(f"flush_every: expected an integer >= 1 (frames), got {flush_every!r}")
        if flush_interval_s is not None and not (flush_interval_s > 0 and math.isfinite(flush_interval_s)):
            raise ValueError(f"flush_interval_s: expected a positive time (s) or None, got {flush_interval_s}")
        dtype = np.dtype(dtype)
        if dtype not in (np.dtype(np.uint8), np.dtype(np.uint16)):
            raise ValueError(f"dtype: expected uint8 or uint16, got {dtype}")
        try:
            settings_json = json.dumps({} if settings is None else settings)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"settings: expected JSON-ready data, got {exc}") from exc
        if not path.parent.is_dir():
            raise RecordingError(f"recording {path}: can't be written, the folder {path.parent} does not exist")
        if path.is_dir():
            raise RecordingError(f"recording {path}: can't be written, it is a folder")
        if path.exists() and not overwrite:
            raise RecordingError(f"recording {path}: already exists (pass overwrite to replace it)")
        if not os.access(path.parent, os.W_OK):
            raise RecordingError(f"recording {path}: can't be written, no write permission in {path.parent}")
        self.path = path
        self.calibration = calibration
        self.spec = spec
        w, h = calibration.camera_size
        self.image_shape = (h, w)
        self.dtype = dtype
        self.flush_every = flush_every
        self.flush_interval_s = flush_interval_s
        self._frame_bytes = h * w * dtype.itemsize
        self._block = np.empty((flush_every, h, w), dtype)
        self._meta = {name: np.empty(flush_every, dt) for name, dt in _PER_FRAME}
        self._n_buffered = 0
        self._buffer_since = 0.0
        self.n_flushed = 0
        self.frames_lost = 0
        self._closed = False
        self._error: str | None = None
        self._fd = -1
        self._reserved = 0
        self._eoa = 0
        self._named = False  # the file has its name (before: a partial file, removed on a failure)
        tmp = path.parent / f".{path.name}.{os.getpid()}.partial"
        try:
            self._file = h5py.File(tmp, "w", libver="latest")
        except (OSError, RuntimeError) as exc:
            _remove(tmp)
            raise RecordingError(f"recording {path}: can't be written ({_reason(exc)})") from exc
        try:
            self._create(settings_json)
            self._file.swmr_mode = True
            self._file.flush()
            self._fd = os.open(tmp, os.O_RDWR)
            self._eoa = _superblock_eoa(self._fd) or os.fstat(self._fd).st_size
            self._reserve(self._frame_bytes * flush_every)
            os.replace(tmp, path)
            self._named = True
        except BaseException as exc:
            self._abandon()
            _remove(tmp)
            if isinstance(exc, RecordingError):
                raise
            if isinstance(exc, (OSError, RuntimeError)):
                raise RecordingError(f"recording {path}: can't be written ({_reason(exc)})") from exc
            raise

    def _create(self, settings_json: str) -> None:
        f = self._file
        self._frames_ds, self._meta_ds = _create_datasets(f, self.image_shape, self.dtype)
        a = f.attrs
        a["format"] = FORMAT
        a["format_version"] = FORMAT_VERSION
        a["pattern_spec"] = self.spec.model_dump_json()
        a["calibration"] = calibration_text(self.calibration)
        a["rig_settings"] = settings_json
        a["created"] = _utc_now()
        a["closed"] = " " * 40  # fixed room for the close time (attributes can't grow in SWMR mode)
        a["complete"] = False
        a["n_frames"] = np.int64(-1)

    # -- state

    @property
    def n_frames(self) -> int:
        """Frames written so far (flushed or in the current block)."""
        return self.n_flushed + self._n_buffered

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._closed:
            return
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- writing

    def write(self, frame: Frame, host_time: float | None = None) -> None:
        """Add one frame (``host_time``: ``time.time()`` at arrival; default now).

        Raises
        ------
        ValueError
            An image of another size or dtype than the recording's.
        RecordingError
            The recorder is closed, or the disk became full (the file then holds every frame up
            to the last flush and is closed).
        """
        if self._closed:
            raise RecordingError(f"recording {self.path}: write() after close()"
                                 + (f" (it failed: {self._error})" if self._error else ""))
        if not isinstance(frame, Frame):
            raise TypeError(f"frame: expected a rig.devices.Frame, got {type(frame).__name__}")
        image = frame.image
        if not isinstance(image, np.ndarray) or image.shape != self.image_shape or image.dtype != self.dtype:
            raise ValueError(f"frame.image: expected {self.image_shape} {self.dtype} (the calibrated camera), got "
                             f"{getattr(image, 'shape', None)} {getattr(image, 'dtype', type(image).__name__)}")
        k = self._n_buffered
        if k == 0:
            self._buffer_since = time.monotonic()
        self._block[k] = image
        m = self._meta
        m["trigger_index"][k] = frame.trigger_index
        m["timestamp"][k] = frame.timestamp
        m["host_time"][k] = time.time() if host_time is None else host_time
        m["pattern_index"][k] = frame.pattern_index
        m["exposure_us"][k] = frame.exposure_us
        self._n_buffered = k + 1
        if self._n_buffered == self.flush_every or (
                self.flush_interval_s is not None
                and time.monotonic() - self._buffer_since >= self.flush_interval_s):
            self.flush()

    def flush(self) -> None:
        """Write the current block and flush the file: a crash after this keeps every frame so far."""
        if self._closed:
            raise RecordingError(f"recording {self.path}: flush() after close()")
        b = self._n_buffered
        if b == 0:
            return
        try:
            self._reserve(b * self._frame_bytes)
        except RecordingError:
            self.frames_lost += b
            self._n_buffered = 0
            self._fail()
            raise
        a, z = self.n_flushed, self.n_flushed + b
        frames = self._frames_ds
        try:
            frames.resize(z, axis=0)
            for k in range(b):  # one chunk per frame, uncompressed: straight to the file
                frames.id.write_direct_chunk((a + k, 0, 0), self._block[k])
            for name, ds in self._meta_ds.items():
                ds.resize(z, axis=0)
                ds[a:z] = self._meta[name][:b]
            self._file.flush()
        except (OSError, RuntimeError) as exc:
            self.frames_lost += b
            self._n_buffered = 0
            self._fail(_reason(exc))
            raise RecordingError(f"recording {self.path}: writing failed ({_reason(exc)}); "
                                 f"{self._kept()}") from exc
        self.n_flushed = z
        self._n_buffered = 0
        self._eoa = _superblock_eoa(self._fd) or self._eoa + b * self._frame_bytes

    def _reserve(self, block_bytes: int) -> None:
        """Make sure the disk holds the next block and the metadata after it, before HDF5 writes them.

        It reserves two blocks ahead when it can (fewer calls), and just the next one when only that fits;
        it fails only when the next block doesn't fit, and then says how much that needs.
        """
        need = self._eoa + block_bytes + _RESERVE_MARGIN
        if need <= self._reserved:
            return
        ahead = max(self._eoa + 2 * self._frame_bytes * self.flush_every + _RESERVE_MARGIN, need)
        for target in dict.fromkeys((ahead, need)):
            try:
                os.posix_fallocate(self._fd, 0, target)
            except OSError as exc:
                if exc.errno in _FULL_ERRNOS and target > need:
                    continue  # two blocks don't fit: the next one may
                if exc.errno in _FULL_ERRNOS:
                    raise RecordingError(f"recording {self.path}: {self._no_room(exc.errno, need - self._eoa)}; "
                                         f"{self._kept()} ({exc.strerror})") from exc
                if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                    raise RecordingError(f"recording {self.path}: can't reserve disk space ({exc.strerror})") from exc
                if _free_bytes(self.path.parent) < need - self._eoa:  # no fallocate on this filesystem: check
                    raise RecordingError(f"recording {self.path}: {self._no_room(errno.ENOSPC, need - self._eoa)}; "
                                         f"{self._kept()}") from exc
                return
            self._reserved = target
            return

    def _no_room(self, error: int, block: int) -> str:
        """Why the next ``block`` bytes found no room, in numbers that agree with each other."""
        if error == errno.EFBIG:
            return f"the file reached the size limit (the next block needs {_mb(block)})"
        if error == errno.EDQUOT:
            return f"the disk quota is used up (the next block needs {_mb(block)})"
        free = _free_bytes(self.path.parent)
        if free < block:
            return f"the disk is full ({_mb(free)} free, the next block needs {_mb(block)})"
        return f"the disk refused the {_mb(block)} of the next block (it reports {_mb(free)} free)"

    def _kept(self) -> str:
        """What a failed write leaves: no recording at all (while it is being made), or its flushed frames."""
        if not self._named:
            return "no recording was made"
        if self.n_flushed == 0:
            return "the file holds no frame"
        return f"the file keeps the {self.n_flushed} frames flushed before"

    def _fail(self, reason: str = "the disk is full") -> None:
        """Close after an error: the file keeps what was flushed, marked incomplete."""
        self._error = reason
        self._closed = True
        try:
            self._file.close()
        except (OSError, RuntimeError):
            pass  # what was flushed is on disk; the file stays marked incomplete
        self._trim()

    def _abandon(self) -> None:
        try:
            self._file.close()
        except (OSError, RuntimeError):
            pass
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def _trim(self) -> None:
        """Give back the reserve beyond HDF5's end of allocation and close the descriptor."""
        if self._fd < 0:
            return
        try:
            eoa = _superblock_eoa(self._fd)
            if eoa is not None and os.fstat(self._fd).st_size > eoa:
                os.ftruncate(self._fd, eoa)
        except OSError:
            pass  # a file longer than its data is still a good file
        finally:
            os.close(self._fd)
            self._fd = -1

    def abort(self) -> None:
        """Write the last block and close the file without marking it complete (a failed capture)."""
        if self._closed:
            return
        try:
            self.flush()
        except RecordingError:
            return  # already closed by the failure
        try:
            self._file.attrs["n_frames"] = np.int64(self.n_flushed)
            self._file.close()
        except (OSError, RuntimeError) as exc:
            self._fail(_reason(exc))
            return
        self._closed = True
        self._trim()

    def close(self) -> None:
        """Write the last block, mark the recording complete, close the file."""
        if self._closed:
            return
        self.flush()
        a = self._file.attrs
        try:
            a["complete"] = True
            a["n_frames"] = np.int64(self.n_flushed)
            a.modify("closed", _utc_now().ljust(40))
            self._file.flush()
            self._file.close()
        except (OSError, RuntimeError) as exc:
            self._fail(_reason(exc))
            raise RecordingError(f"recording {self.path}: closing failed ({_reason(exc)}); "
                                 f"{self._kept()}") from exc
        self._closed = True
        self._trim()


_META_CHUNK = 4096  # rows per chunk of the per-frame datasets


def _create_datasets(f: h5py.File, image_shape: tuple[int, int], dtype, n: int = 0):
    """The documented datasets, ``n`` rows long: (frames, {name: per-frame dataset})."""
    h, w = image_shape
    frames = f.create_dataset("frames", shape=(n, h, w), maxshape=(None, h, w), dtype=dtype, chunks=(1, h, w))
    meta = {name: f.create_dataset(name, shape=(n,), maxshape=(None,), dtype=dt, chunks=(_META_CHUNK,))
            for name, dt in _PER_FRAME}
    return frames, meta


def _whole_rows(frames: h5py.Dataset, datasets: dict, n: int, size: int, base: int) -> int:
    """How many leading rows (< ``n``) of a truncated file have their image and every per-frame value
    inside its first ``size`` bytes (chunk addresses from HDF5's chunk index)."""

    def inside(ds: h5py.Dataset, coord: tuple[int, ...]) -> bool:
        try:
            info = ds.id.get_chunk_info_by_coord(coord)
        except (OSError, RuntimeError, ValueError, KeyError):  # the chunk index itself is past the cut
            return False
        return info.byte_offset is not None and base + info.byte_offset + info.size <= size

    h, w = frames.shape[1:]
    checked: dict[tuple[str, int], bool] = {}
    for i in range(n):
        for name, ds in datasets.items():
            chunk = i // _META_CHUNK * _META_CHUNK
            if (name, chunk) not in checked:
                checked[name, chunk] = inside(ds, (chunk,))
            if not checked[name, chunk]:
                return i
        if not inside(frames, (i, 0, 0)):
            return i
    return n


class Recording:
    """A recording opened for reading (:meth:`open`); also a context manager.

    Attributes
    ----------
    path : Path
    n_frames : int, frames readable (all datasets agree up to it; of a truncated file, its whole frames)
    n_frames_written : int, rows the datasets hold (more than ``n_frames`` when ``truncated``)
    truncated : bool, the file is shorter than its HDF5 superblock says (cut short by a copy or transfer)
    file_size, expected_size : int, bytes: the file's size, and the size its superblock gives
    frames : h5py.Dataset (T, H, W), lazy; rows ``>= n_frames`` are not valid
    trigger_indices, timestamps, host_times, pattern_indices, exposure_us : (n_frames,) arrays
    spec : PatternSpec
    calibration : Calibration
    settings : dict, the rig's settings
    complete : bool, False when the writer was killed or failed before close(), or the file was repaired
    repaired : str, what :func:`repair_recording` did to a truncated file ("" if nothing)
    created, closed : str, ISO 8601 UTC ("" closed when it never was)
    """

    def __init__(self, path: Path, file: h5py.File, truncation: tuple[int, int] | None = None, base: int = 0):
        self.path = path
        self._file = file
        self.truncated = truncation is not None
        self.file_size, self.expected_size = truncation if truncation else (path.stat().st_size,) * 2
        self._base = base
        self._whole: int | None = None
        try:
            a = file.attrs
            fmt = _attr_str(a.get("format"))
            if fmt != FORMAT:
                raise RecordingFormatError(f"recording {path}: not a facetrack recording (format attribute "
                                           f"{fmt!r}, expected {FORMAT!r})")
            version = a.get("format_version")
            version = version.item() if isinstance(version, np.generic) else version
            if version != FORMAT_VERSION:
                raise RecordingFormatError(f"recording {path}: format_version {version!r}, this facetrack reads "
                                           f"version {FORMAT_VERSION}")
            missing = [n for n in ("frames",) + tuple(n for n, _ in _PER_FRAME) if n not in file]
            if missing:
                raise RecordingFormatError(f"recording {path}: missing datasets {', '.join(missing)}")
            self.spec = PatternSpec.model_validate_json(_attr_str(a["pattern_spec"]))
            self.calibration = calibration_from_text(_attr_str(a["calibration"]))
            self.settings = json.loads(_attr_str(a.get("rig_settings", "{}")))
            self.complete = bool(a.get("complete", False))
            self.created = _attr_str(a.get("created", ""))
            self.repaired = _attr_str(a.get("repaired", ""))
            self.closed = _attr_str(a.get("closed", "")).strip()
            self.frames = file["frames"]
            self._datasets = {name: file[name] for name, _ in _PER_FRAME}
            self._load_index()
        except (KeyError, ValueError, CalibrationError, OSError, RuntimeError) as exc:
            if isinstance(exc, RecordingFormatError):
                raise
            if self.truncated:
                raise RecordingFormatError(f"recording {path}: {_truncated_text(*truncation)}, and its header is "
                                           f"in the missing part: no frame can be read ({_reason(exc)})") from exc
            if isinstance(exc, (OSError, RuntimeError)):
                raise
            raise RecordingFormatError(f"recording {path}: unreadable header ({exc})") from exc

    def _load_index(self) -> None:
        ds = self._datasets
        n = min([self.frames.shape[0]] + [d.shape[0] for d in ds.values()])
        self.n_frames_written = int(n)
        if self.truncated:
            if self._whole is None:
                self._whole = _whole_rows(self.frames, ds, int(n), self.file_size, self._base)
            n = self._whole
        self.n_frames = int(n)
        self.trigger_indices = ds["trigger_index"][:n]
        self.timestamps = ds["timestamp"][:n]
        self.host_times = ds["host_time"][:n]
        self.pattern_indices = ds["pattern_index"][:n]
        self.exposure_us = ds["exposure_us"][:n]

    @classmethod
    def open(cls, path: str | os.PathLike) -> "Recording":
        """Open a recording, also one whose writer was killed or is still writing.

        Raises
        ------
        RecordingError
            No such file; RecordingFormatError for a file that isn't a recording of this version.
        """
        path = Path(path)
        if not path.is_file():
            raise RecordingError(f"recording {path}: no such file")
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError as exc:
            raise RecordingError(f"recording {path}: can't be read ({exc.strerror})") from exc
        try:
            sb, truncation = read_superblock(fd), _truncation(fd)
            damage = _superblock_damage(fd, sb)
        finally:
            os.close(fd)
        if damage:  # HDF5 reading it in SWMR mode would retry for ever
            raise RecordingFormatError(f"recording {path}: not a readable HDF5 file ({damage})")
        if truncation is not None:
            return cls._open_truncated(path, sb, truncation)
        try:
            file = h5py.File(path, "r", swmr=True)
        except (OSError, RuntimeError, ValueError):
            try:  # a file written without SWMR (HDF5 before 1.10 format)
                file = h5py.File(path, "r")
            except (OSError, RuntimeError, ValueError) as exc:
                raise RecordingFormatError(f"recording {path}: not a readable HDF5 file ({_reason(exc)})") from exc
        try:
            return cls(path, file)
        except BaseException:
            file.close()
            raise

    @classmethod
    def _open_truncated(cls, path: Path, sb: Superblock, truncation: tuple[int, int]) -> "Recording":
        padded = _PaddedFile(path, sb)
        try:
            file = h5py.File(padded, "r")
        except (OSError, RuntimeError, ValueError) as exc:
            padded.close()
            raise RecordingFormatError(f"recording {path}: {_truncated_text(*truncation)}, and HDF5 can't read "
                                       f"what is left ({_reason(exc)})") from exc
        try:
            rec = cls(path, file, truncation, sb.base_address)
        except BaseException as exc:
            file.close()
            padded.close()
            if isinstance(exc, RecordingFormatError) and "truncated" not in str(exc):
                reason = str(exc).removeprefix(f"recording {path}: ")
                raise RecordingFormatError(f"recording {path}: {_truncated_text(*truncation)}, and its header is in "
                                           f"the missing part: no frame can be read ({reason})") from exc
            raise
        rec._padded = padded
        return rec

    def require_whole(self) -> None:
        """Raise :class:`RecordingError` if the file is truncated (what to replay, decode or batch first)."""
        if self.truncated:
            raise RecordingError(
                f"recording {self.path}: {_truncated_text(self.file_size, self.expected_size)}; "
                f"{self.n_frames} of its {self.n_frames_written} frames are whole. Not replaying it: "
                f"`rig recording repair {self.path}` rewrites it with the {self.n_frames} whole frames")

    def refresh(self) -> int:
        """Re-read the frame count of a recording still being written; returns ``n_frames``."""
        if self._file.swmr_mode:
            for d in (self.frames, *self._datasets.values()):
                d.refresh()
        self._load_index()
        return self.n_frames

    @property
    def image_shape(self) -> tuple[int, int]:
        return tuple(self.frames.shape[1:])

    @property
    def duration_s(self) -> float:
        """s, from the first frame's exposure start to the last's (0 for fewer than two frames)."""
        return float(self.timestamps[-1] - self.timestamps[0]) if self.n_frames > 1 else 0.0

    def __len__(self) -> int:
        return self.n_frames

    def frame(self, i: int) -> Frame:
        """Frame ``i`` (row of the file, 0 <= i < n_frames)."""
        if not 0 <= i < self.n_frames:
            raise IndexError(f"i: expected 0 <= i < {self.n_frames}, got {i}")
        return self._frame(i, self.frames[i])

    def _frame(self, i: int, image: np.ndarray) -> Frame:
        image.setflags(write=False)
        return Frame(image=image, trigger_index=int(self.trigger_indices[i]), timestamp=float(self.timestamps[i]),
                     exposure_us=float(self.exposure_us[i]), pattern_index=int(self.pattern_indices[i]))

    def iter_frames(self, start: int = 0, stop: int | None = None, block: int = 32) -> Iterator[Frame]:
        """The frames ``start .. stop - 1`` in file order, read ``block`` at a time."""
        stop = self.n_frames if stop is None else min(int(stop), self.n_frames)
        start = int(start)
        if start < 0:
            raise ValueError(f"start: expected a row >= 0, got {start}")
        for a in range(start, stop, block):
            z = min(a + block, stop)
            chunk = self.frames[a:z]
            for k in range(z - a):
                yield self._frame(a + k, chunk[k].copy())

    def summary(self) -> str:
        """A few lines for people: size, rate, drops, spec, completeness."""
        size = f"{self.image_shape[1]}x{self.image_shape[0]} {self.frames.dtype}"
        if self.truncated:
            lines = [f"recording {self.path}: TRUNCATED, {self.n_frames} whole frames of {size} "
                     f"({self.n_frames_written - self.n_frames} of the {self.n_frames_written} written are cut off)",
                     f"  {_truncated_text(self.file_size, self.expected_size)}; "
                     f"`rig recording repair {self.path}` rewrites it with the {self.n_frames} whole frames"]
        else:
            state = ("complete" if self.complete else "INCOMPLETE (repaired)" if self.repaired
                     else "INCOMPLETE (writer killed or failed)")
            lines = [f"recording {self.path}: {self.n_frames} frames of {size}, {state}"]
            if self.repaired:
                lines.append(f"  repaired {self.repaired}")
        if self.n_frames > 1:
            d = self.duration_s
            span = int(self.trigger_indices.max() - self.trigger_indices.min()) + 1
            lost = span - len(np.unique(self.trigger_indices))
            rate = (self.n_frames - 1) / d if d > 0 else float("nan")
            lines.append(f"  {d:.3f} s at {rate:.1f} frames/s; trigger indices {int(self.trigger_indices.min())}"
                         f"..{int(self.trigger_indices.max())}, {lost} missing")
        s = self.spec
        lines.append(f"  patterns: {s.n_patterns} shifts {[round(x, 4) for x in s.shifts]} rad, pitch {s.pitch:g} px, "
                     f"{s.width}x{s.height} {s.orientation.value}")
        lines.append(f"  created {self.created}" + (f", closed {self.closed}" if self.closed else ""))
        return "\n".join(lines)

    def close(self) -> None:
        self._file.close()
        padded = getattr(self, "_padded", None)
        if padded is not None:
            padded.close()

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


def _attr_str(value) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    return "" if value is None else str(value)


def _reason(exc: BaseException) -> str:
    """The operating system's words for a failure (HDF5 buries them in a long message)."""
    text = str(exc)
    key = "error message = '"
    if key in text:
        return text.split(key, 1)[1].split("'", 1)[0]
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror.splitlines()[0]
    return text.splitlines()[0] if text else type(exc).__name__


def _free_bytes(folder: Path) -> int:
    try:
        st = os.statvfs(folder)
    except OSError:
        return 0
    return st.f_bavail * st.f_frsize


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass
