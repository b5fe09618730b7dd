"""A recording cut short (a copy that ran out of room, an interrupted transfer) reads as truncated, never as complete.

A real recording of 46 frames (frame ``t``'s image a function of ``t``) is cut at several points. At every
cut, `Recording.open` says truncated and gives only its whole frames, exactly as recorded; `rig recording
info` says so (exit 1); `rig recording repair` rewrites it as a good file of those frames; a replay refuses it.
"""

import argparse
import os
import shutil
import struct

import h5py
import numpy as np
import pytest

from rig.devices import Frame
from rig.patterns import PatternSpec
from rig.record import Recorder, Recording, RecordingError, RecordingFormatError, replay_frames
from rig.cli.record import add_parser
from rig.record.recording import check_not_truncated, clear_write_flag, read_superblock
from rig.record.repair import repair_recording
from rig.sim.calibration import simulated_calibration

pytestmark = pytest.mark.timeout(60)  # reading past the cut in SWMR mode used to wait for ever

N_FRAMES = 46
BASE = (np.arange(480 * 640, dtype=np.int64).reshape(480, 640) * 7) % 251


def image(t: int) -> np.ndarray:
    return ((BASE + 3 * t) % 251 + 1).astype(np.uint8)  # never all zeros, so a zero-filled frame shows


def write_recording(path, n=N_FRAMES, close=True):
    rec = Recorder(path, simulated_calibration(), PatternSpec(), {"writer": "test"}, flush_every=10,
                   flush_interval_s=None)
    for t in range(n):
        rec.write(Frame(image(t), t, t / 120, 8000.0, t % 3), host_time=1000.0 + t)
    if close:
        rec.close()
    else:
        rec.flush()
    return rec


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "full.h5"
    write_recording(path)
    return path


def expected_whole(original, cut: int) -> int:
    """Leading frames whose image chunk and per-frame chunks end within ``cut`` bytes (read from the intact file)."""
    with h5py.File(original, "r") as f:
        meta_end = max(f[n].id.get_chunk_info(0).byte_offset + f[n].id.get_chunk_info(0).size
                       for n in ("trigger_index", "timestamp", "host_time", "pattern_index", "exposure_us"))
        if meta_end > cut:
            return 0
        n = 0
        while n < N_FRAMES:
            info = f["frames"].id.get_chunk_info_by_coord((n, 0, 0))
            if info.byte_offset + info.size > cut:
                break
            n += 1
        return n


def cut_copy(original, tmp_path, fraction: float):
    path = tmp_path / f"cut{fraction}.h5"
    shutil.copyfile(original, path)
    cut = int(os.path.getsize(original) * fraction)
    os.truncate(path, cut)
    return path, cut


def run(argv) -> int:
    parser = argparse.ArgumentParser(prog="rig")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


CUTS = [0.98, 0.9, 0.5, 0.3, 0.2, 0.05]


def test_the_superblock_gives_the_size_of_a_complete_recording(original):
    fd = os.open(original, os.O_RDONLY)
    try:
        sb = read_superblock(fd)
    finally:
        os.close(fd)
    assert sb.version in (2, 3) and sb.offset == 0 and sb.end_of_file == os.path.getsize(original)
    check_not_truncated(original)
    with Recording.open(original) as r:
        assert not r.truncated and r.n_frames == r.n_frames_written == N_FRAMES and r.complete


def superblock_of(path):
    fd = os.open(path, os.O_RDONLY)
    try:
        return read_superblock(fd)
    finally:
        os.close(fd)


def test_superblock_versions_0_and_1_are_read_too(tmp_path):
    for libver, version in (("earliest", 0), ("v108", 2)):
        path = tmp_path / f"{libver}.h5"
        with h5py.File(path, "w", libver=libver) as f:
            f["x"] = np.arange(100_000)
        sb = superblock_of(path)
        assert sb.version == version and sb.end_of_file == os.path.getsize(path)
    # version 1 (h5py can't make one): signature, versions, sizes of offsets (4) and lengths, K values, flags,
    # indexed-storage K, then base, free-space, end-of-file and driver-information addresses (spec II.A)
    v1 = (b"\x89HDF\r\n\x1a\n" + bytes([1, 0, 0, 0, 0, 4, 8, 0]) + struct.pack("<HHIHH", 4, 16, 0, 32, 0)
          + struct.pack("<4I", 0, 0xFFFFFFFF, 123456, 0xFFFFFFFF) + bytes(64))
    (tmp_path / "v1.h5").write_bytes(v1)
    sb = superblock_of(tmp_path / "v1.h5")
    assert (sb.version, sb.size_of_offsets, sb.end_of_file) == (1, 4, 123456)
    path = tmp_path / "userblock.h5"  # the superblock after a 512-byte user block
    with h5py.File(path, "w", userblock_size=512) as f:
        f["x"] = np.arange(1000)
    sb = superblock_of(path)
    assert sb.offset == 512 and sb.end_of_file == os.path.getsize(path)
    (tmp_path / "text.h5").write_bytes(b"not hdf5" * 100)
    fd = os.open(tmp_path / "text.h5", os.O_RDONLY)
    try:
        assert read_superblock(fd) is None
    finally:
        os.close(fd)


@pytest.mark.parametrize("fraction", CUTS)
def test_a_cut_recording_opens_as_truncated_with_only_its_whole_frames(original, tmp_path, fraction):
    path, cut = cut_copy(original, tmp_path, fraction)
    whole = expected_whole(original, cut)
    with Recording.open(path) as r:
        assert r.truncated and r.file_size == cut and r.expected_size == os.path.getsize(original)
        assert r.n_frames == whole and r.n_frames_written == N_FRAMES
        frames = list(r.iter_frames())
        assert len(frames) == whole
        for t, f in enumerate(frames):
            assert f.trigger_index == t and f.pattern_index == t % 3
            np.testing.assert_array_equal(f.image, image(t))
        np.testing.assert_array_equal(r.host_times, 1000.0 + np.arange(whole))
        summary = r.summary()
        assert "TRUNCATED" in summary and f"{whole} whole frames" in summary and "complete" not in summary
        assert "rig recording repair" in summary
    with pytest.raises(RecordingError, match="truncated"):
        check_not_truncated(path)


def test_half_a_recording_is_no_longer_46_complete_frames(original, tmp_path, capsys):
    """The case of the issue: half the bytes cut off."""
    path, cut = cut_copy(original, tmp_path, 0.5)
    whole = expected_whole(original, cut)
    assert 15 <= whole < N_FRAMES // 2 + 1
    assert run(["recording", "info", str(path)]) == 1
    out = capsys.readouterr().out
    assert f"TRUNCATED, {whole} whole frames" in out and f"{N_FRAMES} frames" not in out
    assert f"{N_FRAMES - whole} of the {N_FRAMES} written are cut off" in out


@pytest.mark.parametrize("fraction", [0.9, 0.5, 0.2])
def test_repair_rewrites_a_good_file_with_the_whole_frames(original, tmp_path, capsys, fraction):
    path, cut = cut_copy(original, tmp_path, fraction)
    whole = expected_whole(original, cut)
    with Recording.open(original) as r:
        spec, calibration_text, created = r.spec, r._file.attrs["calibration"], r.created
    assert run(["recording", "repair", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"rewritten with its {whole} whole frames ({N_FRAMES - whole} were cut off" in out
    check_not_truncated(path)
    with h5py.File(path, "r") as f:  # any HDF5 tool opens it: no write flag, HDF5's own size check passes
        assert f["frames"].shape == (whole, 480, 640) and f["frames"].chunks == (1, 480, 640)
        assert not f.attrs["complete"] and int(f.attrs["n_frames"]) == whole
        assert "truncated" in f.attrs["repaired"] and f.attrs["calibration"] == calibration_text
    with Recording.open(path) as r:
        assert not r.truncated and r.n_frames == whole and r.spec == spec and r.created == created
        assert "INCOMPLETE (repaired)" in r.summary()
        for t, f in enumerate(replay_frames(r)):
            assert f.trigger_index == t
            np.testing.assert_array_equal(f.image, image(t))
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no partial file left


def test_repair_to_another_file_leaves_the_truncated_one_alone(original, tmp_path, capsys):
    path, cut = cut_copy(original, tmp_path, 0.7)
    out = tmp_path / "good.h5"
    assert run(["recording", "repair", str(path), "--out", str(out)]) == 0
    assert os.path.getsize(path) == cut
    with Recording.open(out) as r:
        assert r.n_frames == expected_whole(original, cut) and not r.truncated
    assert run(["recording", "repair", str(path), "--out", str(out)]) == 2  # never overwrites
    assert "already exists" in capsys.readouterr().err


def test_a_copy_of_a_recording_still_being_written_and_cut_short(tmp_path):
    """Truncated and with the open-for-writing flag set: reads as truncated, repairs to a good file."""
    live = tmp_path / "live.h5"
    rec = write_recording(live, n=30, close=False)
    try:
        copy = tmp_path / "copy.h5"
        shutil.copyfile(live, copy)
        fd = os.open(copy, os.O_RDONLY)
        try:
            sb = read_superblock(fd)
        finally:
            os.close(fd)
        assert sb.flags & 1  # HDF5's open-for-writing flag
        os.truncate(copy, sb.end_of_file - 2 * 480 * 640)
    finally:
        rec.abort()
    with Recording.open(copy) as r:
        assert r.truncated and 0 < r.n_frames < 30 and not r.complete
        n = r.n_frames
        np.testing.assert_array_equal(r.frames[n - 1], image(n - 1))
    with pytest.raises(RecordingError, match="truncated.*rig recording repair"):
        clear_write_flag(copy)
    assert repair_recording(copy).n_frames == n
    with h5py.File(copy, "r") as f:
        assert f["frames"].shape[0] == n


@pytest.mark.parametrize("fraction", [0.5, 0.05])
def test_replay_refuses_a_truncated_recording(original, tmp_path, fraction):
    path, _ = cut_copy(original, tmp_path, fraction)
    with pytest.raises(RecordingError, match=r"truncated.*Not replaying it: `rig recording repair"):
        replay_frames(path)  # at the call, before any frame
    with Recording.open(path) as r, pytest.raises(RecordingError, match="whole"):
        replay_frames(r, realtime=True)


def test_the_pipeline_refuses_to_replay_a_truncated_recording(original, tmp_path):
    from rig.pipeline import Pipeline, PipelineError

    path, _ = cut_copy(original, tmp_path, 0.5)
    with pytest.raises(PipelineError, match="source: recording .*truncated.*rig recording repair"):
        Pipeline(str(path), results_path=tmp_path / "results.h5")
    assert not (tmp_path / "results.h5").exists()


def test_a_cut_through_the_header_is_a_clear_error(original, tmp_path):
    path = tmp_path / "head.h5"
    shutil.copyfile(original, path)
    os.truncate(path, 4000)
    with pytest.raises(RecordingFormatError, match="truncated: the file has 4000 of the .* bytes.*no frame can be"):
        Recording.open(path)
    os.truncate(path, 40)  # not even a whole superblock: not an HDF5 file
    with pytest.raises(RecordingFormatError):
        Recording.open(path)
