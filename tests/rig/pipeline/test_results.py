"""The results file: rows written are rows read, sorted by frame, untracked frames NaN."""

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
    w = ResultsWriter(path, flush_every=2)
    for k in range(3):
        w.write(*_result(k), latency_ms=1.0)
    # the file is still open for writing (as a killed writer leaves it): a reader sees every flushed row
    w._file.flush()
    r = load_results(path)
    assert not r.complete and r.frame_index.tolist() == [0, 1, 2]
    w.close()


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
