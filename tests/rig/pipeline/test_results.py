"""The results file: rows written are rows read, sorted by frame, untracked frames NaN."""

import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from rig.pipeline.results import ResultsError, ResultsWriter, load_results


def _result(k, n=5, failed=False):
    rng = np.random.default_rng(k)
    meta = {"set_index": k, "set_time": k / 40, "host_time": 0.0, "failed": failed, "recovered": False,
            "residual_rms_mm": None if failed else 0.1 * k, "inlier_fraction": 0.9, "generation": 0,
            "scan_crc32": 1000 + k, "worker_ms": 5.0, "parameter_names": ["smile", "jaw"]}
    arrays = {"fine_vertices": np.zeros((0, 3), np.float32) if failed else rng.normal(size=(n, 3)).astype(np.float32),
              "parameters": np.array([k, -k], np.float64)}
    if k == 0:
        arrays["faces"] = np.array([[0, 1, 2], [2, 3, 4]], np.int32)
    return meta, arrays


def test_rows_round_trip_sorted_by_frame(tmp_path):
    path = tmp_path / "results.h5"
    written = {}
    with ResultsWriter(path, session={"source": "test"}) as w:
        for k in (0, 2, 1, 3):
            meta, arrays = _result(k, failed=(k == 3))
            w.write(meta, arrays, latency_ms=10.0 + k)
            written[k] = arrays["fine_vertices"]
    r = load_results(path)
    assert r.complete and r.session == {"source": "test"}
    assert r.frame_index.tolist() == [0, 1, 2, 3]
    for k in range(3):
        np.testing.assert_array_equal(r.vertices[k], written[k])
    assert np.isnan(r.vertices[3]).all() and r.failed.tolist() == [False, False, False, True]
    assert r.faces.tolist() == [[0, 1, 2], [2, 3, 4]]
    assert r.parameter_names == ("smile", "jaw")
    np.testing.assert_allclose(r.latency_ms, [10, 11, 12, 13])
    assert r.scan_crc32.tolist() == [1000, 1001, 1002, 1003]
    np.testing.assert_allclose(r.residual_rms_mm[:3], [0.0, 0.1, 0.2])
    assert np.isnan(r.residual_rms_mm[3])


def test_an_unclosed_file_reads_up_to_its_last_flush(tmp_path):
    path = tmp_path / "results.h5"
    w = ResultsWriter(path, flush_every=2, flush_interval_s=None)
    for k in range(3):
        w.write(*_result(k), latency_ms=1.0)
    # the file is still open for writing: a reader sees every flushed row, not the block being filled
    r = load_results(path)
    assert not r.complete and r.frame_index.tolist() == [0, 1] and w.n_flushed == 2 and w.n_frames == 3
    w.close()
    r = load_results(path)
    assert r.complete and r.frame_index.tolist() == [0, 1, 2]


_KILLED_WRITER = """
import os, signal, sys, time
from tests.rig.pipeline.test_results import _result
from rig.pipeline.results import ResultsWriter
w = ResultsWriter(sys.argv[1], session={"source": "test"})  # the defaults: 10 rows or 1 s a block
for k in range(7):
    w.write(*_result(k), latency_ms=1.0)
    time.sleep(0.3)
print(getattr(w, "n_flushed", 0), flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_killed_writer_leaves_a_file_with_every_flushed_row(tmp_path):
    path = tmp_path / "results.h5"
    root = Path(__file__).resolve().parents[3]
    run = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(path)], cwd=root, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == -signal.SIGKILL, run.stderr
    r = load_results(path)
    flushed = int(run.stdout.split()[-1])
    assert flushed >= 1  # the 1 s interval flushed blocks while the rows came
    assert not r.complete and r.session == {"source": "test"} and r.parameter_names == ("smile", "jaw")
    assert r.frame_index.tolist() == list(range(flushed))
    for k in range(flushed):
        np.testing.assert_array_equal(r.vertices[k], _result(k)[1]["fine_vertices"])
    assert r.faces.tolist() == [[0, 1, 2], [2, 3, 4]]
    with h5py.File(path, "r", swmr=True) as f:  # as other tools open it
        assert f["vertices"].shape[0] == flushed


def test_the_file_takes_its_name_with_its_first_tracked_frame(tmp_path):
    path = tmp_path / "results.h5"
    path.write_bytes(b"old results")
    w = ResultsWriter(path, flush_every=1)
    assert not path.exists()  # replaced: nothing of the old file stays under the name
    w.write(*_result(0, failed=True), latency_ms=1.0)  # no mesh yet: the layout isn't known, the row waits
    assert not path.exists() and w.n_flushed == 0
    w.write(*_result(1), latency_ms=1.0)
    assert load_results(path).frame_index.tolist() == [0, 1] and w.n_flushed == 2
    w.close()
    r = load_results(path)
    assert r.complete and np.isnan(r.vertices[0]).all() and r.failed.tolist() == [True, False]
    assert [p.name for p in tmp_path.iterdir()] == ["results.h5"]


def test_a_session_without_a_tracked_frame_still_leaves_a_complete_file(tmp_path):
    path = tmp_path / "results.h5"
    ResultsWriter(path).close()
    r = load_results(path)
    assert r.complete and r.frame_index.size == 0


def test_bad_paths_and_foreign_files_give_clear_errors(tmp_path):
    with pytest.raises(ResultsError, match="does not exist"):
        ResultsWriter(tmp_path / "no" / "such" / "results.h5")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "something-else"
    with pytest.raises(ResultsError, match="expected format"):
        load_results(other)
    with pytest.raises(ResultsError, match="no such file"):
        load_results(tmp_path / "missing.h5")
