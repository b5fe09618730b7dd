"""A recorder killed with SIGKILL, or out of disk, leaves a file with every flushed frame and no corrupt file.

The recorders run in real subprocesses. Frame ``t``'s image is a function of ``t``, so the
file's content is checked frame by frame.
"""

import json
import os
import select
import signal
import subprocess
import sys
import textwrap
import uuid

import numpy as np
import pytest

from rig.record import Recording

WRITER = textwrap.dedent("""
    import json, resource, signal, sys
    import numpy as np
    from rig.devices import Frame
    from rig.patterns import PatternSpec
    from rig.record import Recorder, RecordingError
    from rig.sim.calibration import simulated_calibration

    path, flush_every, n_frames, fsize_limit = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    if fsize_limit > 0:  # a file-size limit: the kernel refuses writes past it (EFBIG), like a full disk
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize_limit, fsize_limit))
    base = (np.arange(480 * 640, dtype=np.int64).reshape(480, 640) * 7) % 251
    rec = Recorder(path, simulated_calibration(), PatternSpec(), {"writer": "test"}, flush_every=flush_every,
                   flush_interval_s=None)
    print(json.dumps({"opened": True}), flush=True)
    last = 0
    try:
        for t in range(n_frames):
            rec.write(Frame(((base + t) % 251).astype(np.uint8), t, t / 120, 8000.0, t % 3))
            if rec.n_flushed != last:
                last = rec.n_flushed
                print(json.dumps({"flushed": last}), flush=True)
    except RecordingError as exc:
        print(json.dumps({"error": str(exc), "flushed": rec.n_flushed, "lost": rec.frames_lost}), flush=True)
        sys.exit(3)
    rec.close()
    print(json.dumps({"closed": rec.n_flushed}), flush=True)
""")

BASE = (np.arange(480 * 640, dtype=np.int64).reshape(480, 640) * 7) % 251


def expected_image(t: int) -> np.ndarray:
    return ((BASE + t) % 251).astype(np.uint8)


def start_writer(path, flush_every=10, n_frames=10**9, fsize_limit=0):
    return subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(flush_every), str(n_frames),
                             str(fsize_limit)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def read_message(proc, timeout_s=60.0):
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    if not ready:
        raise TimeoutError("the writer said nothing")
    line = proc.stdout.readline()
    if not line:
        raise RuntimeError(f"the writer ended: {proc.stderr.read()}")
    return json.loads(line)


def check_frames(path, at_least):
    with Recording.open(path) as r:
        assert not r.complete
        assert r.n_frames >= at_least
        np.testing.assert_array_equal(r.trigger_indices, np.arange(r.n_frames))
        for f in r.iter_frames():
            np.testing.assert_array_equal(f.image, expected_image(f.trigger_index))
        return r.n_frames


@pytest.mark.parametrize("flushes", [1, 6])
def test_sigkill_leaves_a_file_with_every_flushed_frame(tmp_path, flushes):
    path = tmp_path / "killed.h5"
    proc = start_writer(path, flush_every=10)
    try:
        assert read_message(proc) == {"opened": True}
        reported = 0
        while reported < 10 * flushes:
            reported = read_message(proc)["flushed"]
        proc.send_signal(signal.SIGKILL)  # the writer goes on between the message and the kill: mid-block
        proc.wait(timeout=30)
    finally:
        proc.kill()
        proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    n = check_frames(path, at_least=reported)
    assert n % 10 == 0  # whole blocks only
    assert [p.name for p in tmp_path.iterdir()] == ["killed.h5"]


def test_a_writer_killed_before_its_first_block_leaves_a_file_that_opens(tmp_path):
    path = tmp_path / "early.h5"
    proc = start_writer(path, flush_every=1000)
    try:
        assert read_message(proc) == {"opened": True}  # the header is on disk, no block yet
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
        proc.communicate()
    assert check_frames(path, at_least=0) == 0


def test_a_file_size_limit_gives_a_clear_error_and_a_good_file(tmp_path):
    path = tmp_path / "limited.h5"
    proc = start_writer(path, flush_every=10, fsize_limit=40_000_000)  # room for about 100 frames
    out, err = proc.communicate(timeout=120)
    messages = [json.loads(line) for line in out.splitlines()]
    last = messages[-1]
    assert proc.returncode == 3, err
    assert last["error"].startswith(f"recording {path}: the file reached the size limit")
    assert "File too large" in last["error"]
    assert f"the file keeps the {last['flushed']} frames flushed before" in last["error"]
    assert 60 <= last["flushed"] <= 130 and last["lost"] == 10
    assert check_frames(path, at_least=last["flushed"]) == last["flushed"]
    assert path.stat().st_size <= 40_000_000
    assert [p.name for p in tmp_path.iterdir()] == ["limited.h5"]


@pytest.fixture
def small_tmpfs(tmp_path):
    """A real 12 MB filesystem (tmpfs), where the machine lets us mount one."""
    mount = tmp_path / f"tmpfs-{uuid.uuid4().hex[:8]}"
    mount.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=12m", "tmpfs", str(mount)], capture_output=True,
                            text=True)
    if result.returncode != 0:
        pytest.skip(f"can't mount a small tmpfs here ({result.stderr.strip() or 'mount failed'}); "
                    "the file-size-limit test covers the same path")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=True)


def test_a_full_disk_gives_a_clear_error_and_a_good_file(small_tmpfs):
    path = small_tmpfs / "full.h5"
    proc = start_writer(path, flush_every=5)
    out, err = proc.communicate(timeout=120)
    last = json.loads(out.splitlines()[-1])
    assert proc.returncode == 3, err
    assert last["error"].startswith(f"recording {path}: the disk is full")
    assert "No space left on device" in last["error"]
    free = os.statvfs(small_tmpfs)
    assert 15 <= last["flushed"] <= 40
    assert check_frames(path, at_least=last["flushed"]) == last["flushed"]
    assert free.f_bavail * free.f_frsize > 0  # stopped before the disk was full to the last byte
    assert [p.name for p in small_tmpfs.iterdir()] == ["full.h5"]


def test_a_reader_sees_every_flushed_frame_while_the_recorder_writes(tmp_path):
    path = tmp_path / "live.h5"
    proc = start_writer(path, flush_every=10)
    try:
        assert read_message(proc) == {"opened": True}
        flushed = read_message(proc)["flushed"]
        with Recording.open(path) as r:
            assert r.n_frames >= flushed and not r.complete
            for _ in range(2):
                flushed = read_message(proc)["flushed"]
                assert r.refresh() >= flushed
                np.testing.assert_array_equal(r.frames[flushed - 1], expected_image(flushed - 1))
    finally:
        proc.kill()
        proc.communicate()


def test_clearing_the_write_flag_lets_any_hdf5_tool_open_a_killed_recording(tmp_path):
    import h5py

    from rig.record import RecordingFormatError, clear_write_flag

    path = tmp_path / "killed.h5"
    proc = start_writer(path, flush_every=10)
    try:
        assert read_message(proc) == {"opened": True}
        reported = read_message(proc)["flushed"]
    finally:
        proc.kill()
        proc.communicate()
    with pytest.raises(OSError, match="file is already open for write"):
        h5py.File(path, "r")
    size_before = path.stat().st_size  # frames and the space reserved for the next block
    assert clear_write_flag(path) is True
    assert clear_write_flag(path) is False
    with h5py.File(path, "r") as f:  # HDF5 checks the superblock's checksum on open
        n = f["frames"].shape[0]
        assert n >= reported and not f.attrs["complete"]
        assert path.stat().st_size < min(size_before, n * 640 * 480 + 200_000)  # the reserve is given back
        np.testing.assert_array_equal(f["frames"][n - 1], expected_image(n - 1))
    check_frames(path, at_least=reported)
    (tmp_path / "text.h5").write_bytes(b"x" * 100)
    with pytest.raises(RecordingFormatError, match="not an HDF5 file with a version 2/3 superblock"):
        clear_write_flag(tmp_path / "text.h5")
