"""The results file as rig.pipeline writes it, read and turned into downloads; the live sink's encoding."""

from __future__ import annotations

import asyncio
import base64
import csv
import io
import json
import zipfile

import cv2
import h5py
import numpy as np
import pytest

from rig.service.live import LiveHub, SessionSink
from rig.service.results import ResultsError, export_zip, markers_json, parameters_csv, parameters_json, read_results

FACES = np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def _quad(k: int) -> np.ndarray:
    return np.array([[0, 0, 800 + k], [10, 0, 800], [10, 10, 800], [0, 10, 800 - k]], np.float32)


def _pipeline_layout(path, order=(2, 0, 1, 3), failed_index=1):
    """A results file in rig.pipeline.results' layout (rows out of order, one failed frame)."""
    n = len(order)
    with h5py.File(path, "w") as f:
        f.attrs.update(format="facetrack-results", format_version=1, complete=True,
                       parameter_names=json.dumps(["smile", "jaw"]))
        verts = np.stack([_quad(k) if k != failed_index else np.full((4, 3), np.nan, np.float32) for k in order])
        f["vertices"] = verts
        f["faces"] = FACES
        f["frame_index"] = np.array(order, np.int64)
        f["set_time"] = np.array(order, np.float64) / 40
        f["parameters"] = np.array([[k, -k] for k in order], np.float64)
        f["residual_rms_mm"] = np.array([0.1 * k if k != failed_index else np.nan for k in order])
        f["inlier_fraction"] = np.full(n, 0.9)
        f["failed"] = np.array([k == failed_index for k in order])


def test_pipeline_results_read_sorted_with_their_names(tmp_path):
    _pipeline_layout(tmp_path / "r.h5")
    r = read_results(tmp_path / "r.h5")
    assert r.frame_index.tolist() == [0, 1, 2, 3] and r.param_names == ["smile", "jaw"]
    np.testing.assert_array_equal(r.params, [[0, 0], [1, -1], [2, -2], [3, -3]])
    np.testing.assert_array_equal(r.vertices[3], _quad(3))
    np.testing.assert_allclose(r.time, [0, 0.025, 0.05, 0.075])
    assert r.failed.tolist() == [False, True, False, False] and r.complete is True
    p = parameters_json(r)
    assert p["residual_rms_mm"] == [0.0, None, pytest.approx(0.2), pytest.approx(0.3)]  # NaN -> null in JSON
    rows = list(csv.reader(io.StringIO(parameters_csv(r))))
    assert rows[2] == ["1", "0.025", "", "0.9", "True", "1.0", "-1.0"]
    with pytest.raises(ResultsError, match="no tracked markers"):
        markers_json(r)


def test_mesh_zips_leave_failed_frames_out(tmp_path):
    _pipeline_layout(tmp_path / "r.h5")
    r = read_results(tmp_path / "r.h5")
    out = export_zip(r, "obj", tmp_path / "exports" / "m.zip")
    with zipfile.ZipFile(out) as zf:
        assert sorted(zf.namelist()) == ["frame_000000.obj", "frame_000002.obj", "frame_000003.obj", "manifest.json"]
        manifest = json.loads(zf.read("manifest.json"))
        assert manifest["failed_frames"] == [1] and manifest["n_faces"] == 2
        text = zf.read("frame_000003.obj").decode()
    v = np.array([[float(x) for x in line.split()[1:]] for line in text.splitlines() if line.startswith("v ")])
    np.testing.assert_allclose(v, _quad(3), atol=1e-5)
    assert [p.name for p in (tmp_path / "exports").iterdir()] == ["m.zip"]  # no temporary left behind
    with pytest.raises(ValueError, match="fmt"):
        export_zip(r, "stl", tmp_path / "x.zip")


def test_unreadable_results_say_why(tmp_path):
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(ResultsError, match="not a readable HDF5 file"):
        read_results(tmp_path / "junk.h5")
    with h5py.File(tmp_path / "empty.h5", "w") as f:
        f["vertices"] = np.zeros((0, 4, 3), np.float32)
    with pytest.raises(ResultsError, match=r"expected /vertices and /faces"):
        read_results(tmp_path / "empty.h5")


def test_sink_scales_previews_and_throttles():
    async def scenario():
        hub = LiveHub()
        hub.attach(asyncio.get_running_loop())
        sub = hub.subscribe("s")
        sink = SessionSink(hub, "s", rates={"preview": 5.0, "mesh": 1000.0, "cloud": 1000.0})
        texture = np.tile(np.linspace(0, 255, 640, dtype=np.float32), (480, 1))
        for k in range(10):  # ten at once: only the first passes the 5-per-second limit
            sink.preview(k, texture)
        sink.mesh(0, np.full((4, 3), np.nan), 0.1, 0.9, 5.0)  # a failed frame is not shown
        sink.cloud(0, np.arange(3 * 50000, dtype=np.float32).reshape(-1, 3))
        await asyncio.sleep(0.05)
        got = []
        while not sub.queue.empty():
            got.append(sub.queue.get_nowait())
        return sink, got

    sink, got = asyncio.run(scenario())
    assert [e.kind for e in got] == ["preview", "cloud"]
    p = json.loads(got[0].data)
    assert (p["width"], p["height"], p["frame"]) == (320, 240, 0)
    image = cv2.imdecode(np.frombuffer(base64.b64decode(p["jpeg"]), np.uint8), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_allclose(image.mean(axis=0), np.linspace(0, 255, 320), atol=4)
    c = json.loads(got[1].data)
    assert c["n"] <= sink.max_cloud_points and c["n"] >= sink.max_cloud_points // 2
    pts = np.frombuffer(base64.b64decode(c["points"]), "<f4").reshape(-1, 3)
    np.testing.assert_array_equal(pts[1], [9, 10, 11])  # every 3rd of the 50000 points


def test_a_slow_subscriber_loses_the_oldest_events_only():
    async def scenario():
        hub = LiveHub(queue_size=4)
        hub.attach(asyncio.get_running_loop())
        sub = hub.subscribe("s")
        for k in range(10):
            hub.publish("s", "message", {"text": str(k)})
        await asyncio.sleep(0.05)
        return sub, [json.loads(sub.queue.get_nowait().data)["text"] for _ in range(4)]

    sub, texts = asyncio.run(scenario())
    assert texts == ["6", "7", "8", "9"] and sub.dropped == 6
