"""Recorder and Recording: the documented HDF5 layout, round trips, clear errors."""

import json

import h5py
import numpy as np
import pytest

from rig.calibration import Calibration
from rig.devices import Frame
from rig.patterns import MarkerSpec, PatternSpec
from rig.record import FORMAT, Recorder, Recording, RecordingError, RecordingFormatError
from rig.sim.calibration import simulated_calibration


@pytest.fixture(scope="module")
def calibration():
    c = simulated_calibration()
    w2c = np.eye(4)
    w2c[:3, 3] = (1.5, -2.25, 700.125)
    return c.replace(world_to_camera=w2c)


SPEC = PatternSpec(pitch=18.0, shifts=(0.0, 2.0, 4.0), marker=MarkerSpec(center=(400.0, 600.0), contrast=0.4))
SETTINGS = {"sequence": {"period_us": 8333}, "camera": "SimCamera", "note": "ünïcode"}


def frames_with_gap(n: int, rng):
    images = rng.integers(0, 256, size=(n, 480, 640), dtype=np.uint8)
    indices = [t for t in range(n + 2) if t not in (5, 6)][:n]  # the camera lost 5 and 6
    return [Frame(images[k], t, 0.5 + t / 120, 8000.0 - k, t % 3) for k, t in enumerate(indices)]


def test_round_trip_of_frames_calibration_spec_and_settings(tmp_path, calibration):
    frames = frames_with_gap(47, np.random.default_rng(0))
    path = tmp_path / "rec.h5"
    with Recorder(path, calibration, SPEC, SETTINGS, flush_every=10) as rec:
        for k, f in enumerate(frames):
            rec.write(f, host_time=1000.0 + k)
        assert rec.n_frames == 47 and rec.n_flushed == 40
    with Recording.open(path) as r:
        assert r.n_frames == len(r) == 47 and r.complete
        assert r.spec == SPEC
        assert r.settings == SETTINGS
        assert isinstance(r.calibration, Calibration)
        for name in ("camera_matrix", "camera_distortion", "projector_matrix", "projector_distortion", "R", "T",
                     "world_to_camera"):
            np.testing.assert_allclose(getattr(r.calibration, name), getattr(calibration, name), rtol=1e-15,
                                       atol=1e-12, err_msg=name)
        assert r.calibration.camera_size == calibration.camera_size
        assert r.calibration.projector_size == calibration.projector_size
        back = list(r.iter_frames())
        assert [f.trigger_index for f in back] == [f.trigger_index for f in frames]
        for a, b in zip(back, frames):
            np.testing.assert_array_equal(a.image, b.image)
            assert (a.timestamp, a.exposure_us, a.pattern_index) == (b.timestamp, b.exposure_us, b.pattern_index)
        np.testing.assert_array_equal(r.host_times, 1000.0 + np.arange(47))
        assert [f.trigger_index for f in r.iter_frames(start=40, stop=44)] == [42, 43, 44, 45]
        assert r.frame(3).trigger_index == 3 and r.frame(5).trigger_index == 7
        assert "47 frames of 640x480 uint8, complete" in r.summary() and "2 missing" in r.summary()


def test_the_file_has_the_documented_layout(tmp_path, calibration):
    """Read with plain h5py, as another tool would."""
    frames = frames_with_gap(12, np.random.default_rng(1))
    path = tmp_path / "rec.h5"
    with Recorder(path, calibration, SPEC, SETTINGS, flush_every=5) as rec:
        for f in frames:
            rec.write(f)
    with h5py.File(path, "r") as f:
        assert f["frames"].shape == (12, 480, 640) and f["frames"].dtype == np.uint8
        assert f["frames"].chunks == (1, 480, 640) and f["frames"].compression is None
        expected = {"trigger_index": np.int64, "timestamp": np.float64, "host_time": np.float64,
                    "pattern_index": np.int64, "exposure_us": np.float64}
        for name, dtype in expected.items():
            assert f[name].shape == (12,) and f[name].dtype == dtype, name
        np.testing.assert_array_equal(f["trigger_index"][:], [f_.trigger_index for f_ in frames])
        a = f.attrs
        assert a["format"] == FORMAT and a["format_version"] == 1
        assert PatternSpec.model_validate_json(a["pattern_spec"]) == SPEC
        assert json.loads(a["rig_settings"]) == SETTINGS
        assert "%YAML" in a["calibration"] and "camera_matrix" in a["calibration"]
        assert bool(a["complete"]) and int(a["n_frames"]) == 12
        assert a["created"].startswith("20") and a["closed"].strip() >= a["created"]


def test_the_reserve_is_trimmed_at_close(tmp_path, calibration):
    path = tmp_path / "rec.h5"
    with Recorder(path, calibration, SPEC, flush_every=30) as rec:
        for f in frames_with_gap(3, np.random.default_rng(2)):
            rec.write(f)
    size = path.stat().st_size
    assert 3 * 640 * 480 < size < 3 * 640 * 480 + 200_000  # the 19 MB reserved for two blocks are given back


def test_an_exception_inside_the_recorder_leaves_it_incomplete_with_its_frames(tmp_path, calibration):
    path = tmp_path / "rec.h5"
    frames = frames_with_gap(4, np.random.default_rng(3))
    with pytest.raises(KeyError):
        with Recorder(path, calibration, SPEC) as rec:
            for f in frames:
                rec.write(f)
            raise KeyError("capture failed")
    with Recording.open(path) as r:
        assert r.n_frames == 4 and not r.complete
        np.testing.assert_array_equal(r.frames[3], frames[3].image)


def test_unwritable_paths_give_a_clear_error_and_no_file(tmp_path, calibration):
    with pytest.raises(RecordingError, match=r"recording .*/missing/rec.h5: can't be written, the folder .* "
                                             r"does not exist"):
        Recorder(tmp_path / "missing" / "rec.h5", calibration, SPEC)
    with pytest.raises(RecordingError, match="can't be written, it is a folder"):
        Recorder(tmp_path, calibration, SPEC)
    # /proc takes no new files, whoever asks (root included)
    with pytest.raises(RecordingError, match=r"recording /proc/rec.h5: can't be written \(No such file or directory\)"):
        Recorder("/proc/rec.h5", calibration, SPEC)
    (tmp_path / "old.h5").write_bytes(b"precious")
    with pytest.raises(RecordingError, match="old.h5: already exists"):
        Recorder(tmp_path / "old.h5", calibration, SPEC)
    assert (tmp_path / "old.h5").read_bytes() == b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.h5"]  # no partial files


def test_overwrite_replaces_the_file(tmp_path, calibration):
    path = tmp_path / "rec.h5"
    path.write_bytes(b"old")
    with Recorder(path, calibration, SPEC, overwrite=True) as rec:
        rec.write(frames_with_gap(1, np.random.default_rng(4))[0])
    with Recording.open(path) as r:
        assert r.n_frames == 1


def test_frames_of_another_size_and_writes_after_close_are_refused(tmp_path, calibration):
    rec = Recorder(tmp_path / "rec.h5", calibration, SPEC)
    with pytest.raises(ValueError, match=r"frame.image: expected \(480, 640\) uint8 \(the calibrated camera\), "
                                         r"got \(480, 641\) uint8"):
        rec.write(Frame(np.zeros((480, 641), np.uint8), 0, 0.0, 8000.0))
    with pytest.raises(ValueError, match=r"got \(480, 640\) uint16"):
        rec.write(Frame(np.zeros((480, 640), np.uint16), 0, 0.0, 8000.0))
    rec.close()
    with pytest.raises(RecordingError, match="write\\(\\) after close\\(\\)"):
        rec.write(Frame(np.zeros((480, 640), np.uint8), 0, 0.0, 8000.0))


def test_flush_interval_flushes_a_slow_stream(tmp_path, calibration, monkeypatch):
    import rig.record.recording as module

    now = [0.0]
    monkeypatch.setattr(module.time, "monotonic", lambda: now[0])
    rec = Recorder(tmp_path / "rec.h5", calibration, SPEC, flush_every=100, flush_interval_s=1.0)
    flushed = []
    for f in frames_with_gap(3, np.random.default_rng(5)):
        rec.write(f)
        flushed.append(rec.n_flushed)
        now[0] += 0.6
    assert flushed == [0, 0, 3]  # the third frame came 1.2 s after the first of the block: all three flushed
    rec.close()


def test_files_that_are_not_recordings_are_refused(tmp_path, calibration):
    with pytest.raises(RecordingError, match="nothing.h5: no such file"):
        Recording.open(tmp_path / "nothing.h5")
    (tmp_path / "text.h5").write_text("not hdf5")
    with pytest.raises(RecordingFormatError, match="text.h5: not a readable HDF5 file"):
        Recording.open(tmp_path / "text.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = 1
    with pytest.raises(RecordingFormatError, match="other.h5: not a facetrack recording"):
        Recording.open(tmp_path / "other.h5")
    path = tmp_path / "v2.h5"
    with Recorder(path, calibration, SPEC):
        pass
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = 2
    with pytest.raises(RecordingFormatError, match="format_version 2, this facetrack reads version 1"):
        Recording.open(path)


def test_an_empty_recording_opens(tmp_path, calibration):
    with Recorder(tmp_path / "rec.h5", calibration, SPEC):
        pass
    with Recording.open(tmp_path / "rec.h5") as r:
        assert r.n_frames == 0 and r.complete and list(r.iter_frames()) == [] and r.duration_s == 0.0
        assert "0 frames of 640x480 uint8, complete" in r.summary()


def test_no_room_for_the_first_block_gives_a_clear_error_and_no_file(tmp_path, calibration, monkeypatch):
    import errno
    import os

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    with pytest.raises(RecordingError, match=r"rec.h5: the disk .*; no recording was made \(No space left"):
        Recorder(tmp_path / "rec.h5", calibration, SPEC)
    assert list(tmp_path.iterdir()) == []  # neither the name nor a partial file


class _Disk:
    """A disk with ``free`` bytes left: posix_fallocate takes what fits, refuses the rest (ENOSPC)."""

    def __init__(self, free: int):
        self.free = free

    def fallocate(self, fd, offset, length):
        import errno
        import os

        grow = offset + length - os.fstat(fd).st_size
        if grow > self.free:
            raise OSError(errno.ENOSPC, "No space left on device")
        os.truncate(fd, max(os.fstat(fd).st_size, offset + length))
        self.free -= max(0, grow)

    def free_bytes(self, folder) -> int:
        return self.free


def _record_until_full(path, calibration, disk, n: int = 200):
    w, h = calibration.camera_size
    image = np.zeros((h, w), np.uint8)
    rec = Recorder(path, calibration, SPEC, flush_every=10, flush_interval_s=None)
    for t in range(n):
        rec.write(Frame(image, t, t / 120, 8000.0))


def test_the_numbers_of_a_full_disk_agree(tmp_path, calibration, monkeypatch):
    import os
    import re

    import rig.record.recording as recording

    block = 10 * 640 * 480
    disk = _Disk(free=int(5.5 * block))
    monkeypatch.setattr(os, "posix_fallocate", disk.fallocate)
    monkeypatch.setattr(recording, "_free_bytes", disk.free_bytes)
    with pytest.raises(RecordingError) as failed:
        _record_until_full(tmp_path / "rec.h5", calibration, disk)
    message = str(failed.value)
    numbers = re.search(r"the disk is full \(([0-9.]+) MB free, the next block needs ([0-9.]+) MB\)", message)
    assert numbers, message
    assert float(numbers[1]) < float(numbers[2])  # not "13.3 MB free, the next block needs 10.3 MB"
    with Recording.open(tmp_path / "rec.h5") as r:
        # every block that fitted was written: two blocks ahead when they fit, then the last one alone
        assert r.n_frames == 50 and f"the file keeps the {r.n_frames} frames flushed before" in message


def test_room_for_one_block_is_enough_to_start(tmp_path, calibration, monkeypatch):
    # The numbers: 30 frames of 640x480 a block (9.2 MB) and the 1 MiB margin need 10.3 MB; with
    # 13.3 MB free a start was refused, "13.3 MB free, the next block needs 10.3 MB" (the reserve asked for two).
    import os

    import rig.record.recording as recording

    disk = _Disk(free=13_300_000)
    monkeypatch.setattr(os, "posix_fallocate", disk.fallocate)
    monkeypatch.setattr(recording, "_free_bytes", disk.free_bytes)
    w, h = calibration.camera_size
    rec = Recorder(tmp_path / "rec.h5", calibration, SPEC, flush_interval_s=None)  # 30 frames a block
    with pytest.raises(RecordingError, match=r"the disk is full \(3\.\d MB free, the next block needs 10\.3 MB\); "
                                             r"the file keeps the 30 frames flushed before"):
        for t in range(60):
            rec.write(Frame(np.zeros((h, w), np.uint8), t, t / 120, 8000.0))
    with Recording.open(tmp_path / "rec.h5") as r:
        assert r.n_frames == 30


def test_sixteen_bit_frames_round_trip(tmp_path, calibration):
    images = np.random.default_rng(6).integers(0, 4096, (3, 480, 640), dtype=np.uint16)
    with Recorder(tmp_path / "rec.h5", calibration, SPEC, dtype=np.uint16) as rec:
        for t, image in enumerate(images):
            rec.write(Frame(image, t, t / 120, 8000.0))
    with Recording.open(tmp_path / "rec.h5") as r:
        assert r.frames.dtype == np.uint16
        for f in r.iter_frames():
            np.testing.assert_array_equal(f.image, images[f.trigger_index])
