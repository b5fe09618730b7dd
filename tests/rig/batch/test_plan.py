"""Planning a batch (names, what is up to date, landmarks), the task's contained failures, the summary files,
the progress line and the command's errors: no cluster, no rendering."""

from __future__ import annotations

import io
import json
import os
import pickle
import sys

import numpy as np
import pytest

from rig.batch import (BatchError, BatchItem, RecordingSummary, load_landmarks, plan_batch, plan_items,
                       track_recording, up_to_date, write_summary)
from rig.batch.run import BatchProgress
from rig.batch.task import SUMMARY_ATTR, partial_path
from rig.cli import main
from rig.cli.batch import ProgressBar
from rig.pipeline.results import ResultsWriter

LANDMARKS = {str(k): [float(k), 0.0, 800.0] for k in (31, 37, 40, 43, 46, 49, 55)}


def _touch(path, mtime_ns: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        path.write_bytes(b"not read by the planner")
    os.utime(path, ns=(mtime_ns, mtime_ns))


def _results(path, mtime_ns: int, *, complete=True, calibration=None, landmarks=None, rows=((False, 0.2),)):
    """A small results file as a batch writes it (its session says what it was made with)."""
    session = {"source": "batch", "recording": "r", "calibration": calibration, "landmarks_given": landmarks}
    w = ResultsWriter(path, session=session)
    for k, (failed, rms) in enumerate(rows):
        w.write({"set_index": k, "failed": failed, "residual_rms_mm": rms},
                {"fine_vertices": np.zeros((4, 3), np.float32)}, 1.0)
    if complete:
        w.close()
    else:
        w.flush()
        w._file.close()  # the writer died after its last flush: complete stays False
    os.utime(path, ns=(mtime_ns, mtime_ns))


T0 = 1_700_000_000_000_000_000


def test_results_are_named_after_the_recordings_and_keep_a_folders_sub_folders(tmp_path):
    _touch(tmp_path / "a.h5", T0)
    _touch(tmp_path / "archive" / "day1" / "s1.h5", T0)
    _touch(tmp_path / "archive" / "day2" / "s1.hdf5", T0)
    _touch(tmp_path / "archive" / ".hidden.h5", T0)
    _touch(tmp_path / "archive" / "notes.txt", T0)
    plan = plan_batch([tmp_path / "a.h5", tmp_path / "archive"], tmp_path / "out")
    got = sorted((p.recording.relative_to(tmp_path).as_posix(), p.results.relative_to(tmp_path).as_posix())
                 for p in plan.to_run)
    assert got == [("a.h5", "out/a.h5"), ("archive/day1/s1.h5", "out/day1/s1.h5"),
                   ("archive/day2/s1.hdf5", "out/day2/s1.h5")]
    assert plan.up_to_date == () and (tmp_path / "out" / "day2").is_dir()
    assert [p.relative_to(tmp_path).as_posix() for p in plan.order] == ["a.h5", "archive/day1/s1.h5",
                                                                       "archive/day2/s1.hdf5"]


def test_an_output_folder_inside_the_input_folder_is_not_searched(tmp_path):
    _touch(tmp_path / "s1.h5", T0)
    _touch(tmp_path / "out" / "s1.h5", T0)  # the results of an earlier batch
    plan = plan_batch([tmp_path], tmp_path / "out")
    assert [p.recording.name for p in plan.to_run] == ["s1.h5"] and plan.n_recordings == 1


def test_plans_that_cant_work_are_refused_naming_why(tmp_path):
    _touch(tmp_path / "x" / "s1.h5", T0)
    _touch(tmp_path / "y" / "s1.h5", T0)
    with pytest.raises(BatchError, match=r"results .*s1.h5: both .*x/s1.h5 and .*y/s1.h5"):
        plan_batch([tmp_path / "x" / "s1.h5", tmp_path / "y" / "s1.h5"], tmp_path / "out")
    with pytest.raises(BatchError, match="that is a recording of the batch"):
        plan_batch([tmp_path / "x" / "s1.h5"], tmp_path / "x")
    with pytest.raises(BatchError, match="no such file or folder"):
        plan_batch([tmp_path / "missing.h5"], tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BatchError, match="holds no recording"):
        plan_batch([tmp_path / "empty"], tmp_path / "out")
    with pytest.raises(BatchError, match="calibration: calibration file .*: no such file"):
        plan_batch([tmp_path / "x"], tmp_path / "out", calibration=tmp_path / "cal.yaml")


def test_auto_landmarks_are_planned_and_bad_landmark_files_refused(tmp_path):
    _touch(tmp_path / "s1.h5", T0)
    assert plan_batch([tmp_path / "s1.h5"], tmp_path / "out", landmarks="auto").landmarks == "auto"
    few = tmp_path / "few.json"
    few.write_text(json.dumps({"31": [0, 0, 800]}))
    with pytest.raises(BatchError, match=r"landmarks .*few.json: expected at least 6 landmarks .* got 1"):
        load_landmarks(few)
    good = tmp_path / "lm.json"
    good.write_text(json.dumps(LANDMARKS))
    assert load_landmarks(good) == {int(k): v for k, v in LANDMARKS.items()}


def test_up_to_date_is_complete_newer_and_made_the_same_way(tmp_path):
    rec, res, cal = tmp_path / "s1.h5", tmp_path / "out" / "s1.h5", tmp_path / "cal.yaml"
    item = BatchItem(rec, res)
    _touch(rec, T0)
    assert up_to_date(item) is None  # no results yet
    (tmp_path / "out").mkdir()
    _results(res, T0 + 10**9, rows=((False, 0.2), (True, np.nan), (False, 0.4)))
    done = up_to_date(item)
    assert done is not None and done.status == "skipped" and done.error is None
    assert (done.frames, done.frames_tracked, done.frames_failed) == (3, 2, 1)
    assert done.residual_rms_mm_median == pytest.approx(0.3)
    _touch(rec, T0 + 2 * 10**9)  # the recording changed since (repaired, re-imported)
    assert up_to_date(item) is None
    _results(res, T0 + 3 * 10**9, complete=False)  # a file its writer never closed
    assert up_to_date(item) is None
    _results(res, T0 + 3 * 10**9)
    assert up_to_date(item) is not None
    _touch(cal, T0)
    assert up_to_date(item, calibration=cal) is None  # made with the recording's own calibration
    _results(res, T0 + 3 * 10**9, calibration=str(cal))
    assert up_to_date(item, calibration=cal) is not None and up_to_date(item) is None
    _touch(cal, T0 + 4 * 10**9)  # the calibration was corrected after the results
    assert up_to_date(item, calibration=cal) is None
    _results(res, T0 + 5 * 10**9, landmarks=LANDMARKS)
    assert up_to_date(item, landmarks={int(k): v for k, v in LANDMARKS.items()}) is not None
    assert up_to_date(item) is None
    assert up_to_date(item, landmarks="auto") is None  # made from given landmarks, not found ones
    _results(res, T0 + 6 * 10**9, landmarks="auto")
    assert up_to_date(item, landmarks="auto") is not None and up_to_date(item) is None


def test_a_skipped_recording_keeps_the_summary_its_batch_stored(tmp_path):
    rec, res = tmp_path / "s1.h5", tmp_path / "out" / "s1.h5"
    _touch(rec, T0)
    (tmp_path / "out").mkdir()
    _results(res, T0 + 10**9)
    import h5py

    stored = RecordingSummary(str(rec), str(res), "tracked", frames=5, frames_tracked=4, frames_failed=1,
                              residual_rms_mm_median=0.25, seconds=12.0, worker="tcp://w:1")
    with h5py.File(res, "a") as f:
        f.attrs[SUMMARY_ATTR] = json.dumps(stored.to_dict())
    os.utime(res, ns=(T0 + 10**9, T0 + 10**9))
    plan = plan_items([BatchItem(rec, res)], tmp_path / "out")
    assert plan.to_run == ()
    (s,) = plan.up_to_date
    assert (s.status, s.frames, s.frames_tracked, s.frames_failed, s.residual_rms_mm_median, s.seconds, s.worker) \
        == ("skipped", 5, 4, 1, 0.25, 0.0, "")
    assert plan_items([BatchItem(rec, res)], tmp_path / "out", force=True).to_run == (BatchItem(rec, res),)


def test_a_recording_that_cant_be_read_is_a_failed_summary_not_an_exception(tmp_path):
    bad = tmp_path / "corrupt.h5"
    bad.write_bytes(b"\x89HDF\r\n\x1a\n" + os.urandom(4000))
    s = track_recording(bad, tmp_path / "out.h5")
    assert s.status == "failed" and s.frames == 0 and "corrupt.h5" in s.error and "RecordingFormatError" in s.error
    assert s.worker == f"local:{os.getpid()}" and s.seconds >= 0
    assert not (tmp_path / "out.h5").exists() and not partial_path(tmp_path / "out.h5").exists()
    s = track_recording(tmp_path / "missing.h5", tmp_path / "out.h5")
    assert s.status == "failed" and "no such file" in s.error


def test_the_task_crosses_to_workers_by_name_and_its_kernels_are_cached():
    """Dask pickles the task function by reference (its module is importable on the workers), and every
    numba kernel the task runs has its on-disk cache, so a worker loads compiled code instead of
    receiving or recompiling it."""
    import importlib
    import pkgutil

    import numba.core.caching
    from numba.core.registry import CPUDispatcher

    import rig.decode
    import tracker.model
    import tracker.registration

    assert len(pickle.dumps(track_recording)) < 200
    uncached, checked = [], 0
    for package in (rig.decode, tracker.registration, tracker.model):
        for info in pkgutil.iter_modules(package.__path__, package.__name__ + "."):
            module = importlib.import_module(info.name)
            for name, value in vars(module).items():
                if isinstance(value, CPUDispatcher) and value.targetoptions.get("inline") != "always":
                    checked += 1
                    if isinstance(value._cache, numba.core.caching.NullCache):
                        uncached.append(f"{info.name}.{name}")
    assert checked > 20 and uncached == []


def test_summary_files_hold_the_same_rows(tmp_path):
    rows = [RecordingSummary("a.h5", "out/a.h5", "tracked", 10, 9, 1, 0.21, 30.5, 1.5, 27.0, "tcp://w:1"),
            RecordingSummary("b.h5", "out/b.h5", "failed", error="RecordingFormatError: b.h5: not HDF5")]
    json_path, csv_path = write_summary(tmp_path, rows)
    data = json.loads(json_path.read_text())
    assert data == [r.to_dict() for r in rows]
    assert {"recording", "frames", "frames_tracked", "frames_failed", "residual_rms_mm_median", "seconds",
            "worker", "error"} <= set(data[0]) and data[1]["error"] and data[0]["error"] is None
    import csv

    with open(csv_path, newline="") as fh:
        table = list(csv.DictReader(fh))
    assert [t["recording"] for t in table] == ["a.h5", "b.h5"]
    assert table[0]["frames_tracked"] == "9" and table[0]["error"] == "" and table[1]["residual_rms_mm_median"] == ""


def test_the_progress_line_says_recordings_done_rate_and_time_left():
    bar = ProgressBar(stream=io.StringIO(), width=10)
    line = bar.line(BatchProgress(total=8, done=3, skipped=1, failed=1, frames=120, frames_tracked=118,
                                  elapsed_s=65.0, frames_per_second=1.846, eta_s=125.0))
    assert line == "[###.......] 3/8 recordings (1 skipped, 1 failed)  1.8 frames/s  1:05 elapsed, 2:05 left"


def test_rig_batch_without_dask_says_what_to_install(tmp_path, monkeypatch, capsys):
    _touch(tmp_path / "s1.h5", T0)
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    assert main(["batch", str(tmp_path / "s1.h5"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "Dask distributed, which is not installed" in err and "pip install 'facetrack[batch]'" in err


@pytest.fixture(scope="module")
def noise_recording(tmp_path_factory):
    """A recording of 4 sets of camera noise from the simulated rig's calibration: it decodes to nothing."""
    from rig.devices import Frame
    from rig.patterns import PatternSpec
    from rig.record import Recorder
    from rig.sim.calibration import simulated_calibration

    rng = np.random.default_rng(3)
    path = tmp_path_factory.mktemp("noise") / "noise.h5"
    settings = {"source": "simulated", "subject": {"kind": "smile", "n_frames": 10}}
    with Recorder(path, simulated_calibration(), PatternSpec(), settings, flush_every=3) as rec:
        for t in range(12):
            rec.write(Frame(rng.integers(0, 256, (480, 640), dtype=np.uint8), t, 0.00833 * t, 8000.0, t % 3))
    return path


def test_a_recording_that_decodes_to_nothing_is_a_failed_decode(noise_recording, tmp_path):
    s = track_recording(noise_recording, tmp_path / "out.h5")
    assert s.status == "failed" and s.frames == 4 and s.frames_tracked == 0
    assert s.error.startswith("RuntimeError: decoding failed: none of its 4 sets decoded to a point cloud"), s.error
    assert s.decode_seconds > 0 and s.decode_cpu_seconds > 0
    assert not (tmp_path / "out.h5").exists() and not partial_path(tmp_path / "out.h5").exists()


def test_a_truncated_recording_is_reported_as_truncated(noise_recording, tmp_path):
    data = noise_recording.read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: len(data) * 2 // 3])  # HDF5 itself would read the missing frames as zeros
    s = track_recording(cut, tmp_path / "out.h5")
    assert s.status == "failed" and "truncated" in s.error and "rig recording repair" in s.error, s.error


def test_a_recording_of_a_real_rig_is_tracked_with_or_without_landmarks(noise_recording, tmp_path):
    import h5py

    real = tmp_path / "real.h5"
    real.write_bytes(noise_recording.read_bytes())
    with h5py.File(real, "a") as f:
        f.attrs["rig_settings"] = json.dumps({"source": "hardware"})
    s = track_recording(real, tmp_path / "out.h5")  # without landmarks the tracker would find the face itself
    assert s.status == "failed" and "decoding failed" in s.error  # it got as far as decoding
    s = track_recording(real, tmp_path / "out.h5", landmarks={int(k): v for k, v in LANDMARKS.items()})
    assert s.status == "failed" and "decoding failed" in s.error  # it got as far as decoding
    s = track_recording(noise_recording, tmp_path / "out.h5", landmarks="auto")  # the simulated rig's, found
    assert s.status == "failed" and "decoding failed" in s.error
