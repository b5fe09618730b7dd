"""How fast the recorder writes, against the camera's raw rate and a plain file written in the same run."""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from rig.devices import Frame
from rig.patterns import PatternSpec
from rig.record.recording import Recorder
from rig.sim.calibration import simulated_calibration

__all__ = ["RecordBenchmark", "record_benchmark", "format_record_benchmark"]


@dataclass(frozen=True)
class RecordBenchmark:
    """Figures of one recorder benchmark.

    Attributes
    ----------
    n_frames : frames written.
    width, height : frame size, pixels (uint8).
    rate_hz : the camera rate the raw rate is computed for.
    raw_mb_per_s : MB/s (1e6 bytes) the camera produces at ``rate_hz``.
    write_mb_per_s : MB/s the recorder sustained, from the first write to the file closed
        (and fsync'ed, with ``fsync``).
    ratio : ``write_mb_per_s / raw_mb_per_s``; at least 2 leaves the recorder room beside the camera.
    frames_per_s : frames the recorder took per second.
    plain_file_mb_per_s : MB/s of the same bytes written to a plain binary file (the peer).
    fsync : whether both timings include getting the data to the disk.
    directory : where the files were written.
    """

    n_frames: int
    width: int
    height: int
    rate_hz: float
    raw_mb_per_s: float
    write_mb_per_s: float
    ratio: float
    frames_per_s: float
    plain_file_mb_per_s: float
    fsync: bool
    directory: str


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def record_benchmark(directory: str | os.PathLike | None = None, n_frames: int = 600, width: int = 640,
                     height: int = 480, rate_hz: float = 120.0, flush_every: int = 30, fsync: bool = True,
                     rng=0) -> RecordBenchmark:
    """Write ``n_frames`` noise frames through :class:`Recorder` and a plain file; time both.

    Parameters
    ----------
    directory : where to write (default a temporary folder; the files are removed afterwards).
    n_frames, width, height : the frames written (uint8).
    rate_hz : camera rate for the raw rate (120 Hz: 640x480 gives 36.9 MB/s).
    flush_every : the recorder's block size, frames.
    fsync : include ``fsync`` of the closed file in both timings (the disk's speed, not the page cache's).
    rng : seed of the noise images.
    """
    if n_frames < 1:
        raise ValueError(f"n_frames: expected at least 1 frame, got {n_frames}")
    gen = np.random.default_rng(rng)
    images = gen.integers(0, 256, size=(8, height, width), dtype=np.uint8)
    frames = [Frame(images[i % len(images)], i, i / rate_hz, 8000.0, i % 3) for i in range(n_frames)]
    calibration = simulated_calibration()
    if calibration.camera_size != (width, height):
        calibration = calibration.replace(camera_size=(width, height))
    bytes_total = n_frames * width * height
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        path = Path(tmp) / "bench.h5"
        t0 = time.perf_counter()
        with Recorder(path, calibration, PatternSpec(), {"benchmark": True}, flush_every=flush_every) as rec:
            for f in frames:
                rec.write(f)
        if fsync:
            _fsync(path)
        t_rec = time.perf_counter() - t0
        plain = Path(tmp) / "bench.raw"
        t0 = time.perf_counter()
        with open(plain, "wb") as out:
            for f in frames:
                out.write(f.image.tobytes())
            out.flush()
            if fsync:
                os.fsync(out.fileno())
        t_plain = time.perf_counter() - t0
        where = str(Path(tmp).parent)
    raw = width * height * rate_hz / 1e6
    write = bytes_total / t_rec / 1e6
    return RecordBenchmark(n_frames=n_frames, width=width, height=height, rate_hz=rate_hz, raw_mb_per_s=raw,
                           write_mb_per_s=write, ratio=write / raw, frames_per_s=n_frames / t_rec,
                           plain_file_mb_per_s=bytes_total / t_plain / 1e6, fsync=fsync, directory=where)


def format_record_benchmark(result: RecordBenchmark) -> str:
    """Lines for people, then one JSON line of the figures."""
    r = result
    return "\n".join([
        f"recorder: {r.n_frames} frames of {r.width}x{r.height} uint8 to {r.directory}"
        f"{' (fsync included)' if r.fsync else ''}",
        f"  camera raw rate at {r.rate_hz:g} Hz   {r.raw_mb_per_s:8.1f} MB/s",
        f"  recorder (HDF5, rig.record)      {r.write_mb_per_s:8.1f} MB/s  = {r.ratio:.1f}x raw, "
        f"{r.frames_per_s:.0f} frames/s",
        f"  plain file, same bytes (peer)    {r.plain_file_mb_per_s:8.1f} MB/s",
        json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(r).items()}),
    ])
