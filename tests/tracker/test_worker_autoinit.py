"""The tracking worker without landmarks: it initializes on the face it finds, loses it, and finds it again."""

import time
from types import SimpleNamespace

import numpy as np

from rig.sim.subject import make_sequence
from tracker.worker import LOST_AFTER, NO_FACE, ScanTracker


def _message(xyz, texture, index):
    meta = {"set_index": index, "set_time": index / 40.0, "host_time": time.time(), "ok": True}
    return SimpleNamespace(arrays={"xyz": np.ascontiguousarray(xyz, dtype=np.float32),
                                   "texture": np.nan_to_num(texture).astype(np.float32)}, meta=meta, seq=index)


def test_worker_initializes_without_landmarks_marks_the_gap_and_finds_the_face_again():
    seq = make_sequence("smile", 3, rng=3, period_frames=20)
    scans = [seq.scan(t) for t in range(3)]
    empty = np.full_like(scans[0].xyz, np.nan)
    stats = {"received": 0, "tracked": 0, "failed": 0}
    worker = ScanTracker(0, 0.0, None, stats)
    assert stats["face"] == "waiting for the first face"
    metas = []
    inputs = [(scans[0].xyz, scans[0].texture), (scans[1].xyz, scans[1].texture)]
    inputs += [(empty, np.zeros(empty.shape[:2]))] * LOST_AFTER + [(scans[2].xyz, scans[2].texture)]
    for k, (xyz, tex) in enumerate(inputs):
        meta, arrays = worker.result(_message(xyz, tex, k))
        metas.append(meta)
        if k == 0:
            assert arrays["faces"].shape[1] == 3
        if k == 1:
            assert stats["face"] == "tracking"
        if k == 1 + LOST_AFTER:
            assert stats["face"] == NO_FACE
    first, second, *gap, again = metas
    assert first["init"] and first["auto_init"] and not first["failed"] and first["face_in_view"]
    assert not second["init"] and not second["failed"] and second["residual_rms_mm"] < 0.5
    assert all(m["failed"] and not m["face_in_view"] for m in gap)
    assert gap[-1]["message"].startswith(NO_FACE)
    assert again["init"] and again["auto_init"] and not again["failed"] and again["residual_rms_mm"] < 0.5
    assert stats["reinitialized"] == 1 and stats["face"] == "tracking"


def test_while_no_face_is_in_view_the_worker_searches_twice_a_second_and_marks_the_scans_between():
    stats = {"received": 0, "tracked": 0, "failed": 0}
    worker = ScanTracker(0, 0.0, None, stats)
    wall = np.zeros((48, 64, 3), np.float32) + np.array([0.0, 0.0, 600.0], np.float32)
    wall[..., 0], wall[..., 1] = np.meshgrid(np.linspace(-200, 200, 64), np.linspace(-150, 150, 48))
    messages = []
    for k, t in enumerate((0.0, 0.1, 0.2, 0.6)):  # set times, s
        m = _message(wall, np.ones(wall.shape[:2]), k)
        m.meta["set_time"] = t
        messages.append(worker.result(m)[0]["message"])
    assert all(m.startswith(NO_FACE) for m in messages)
    searched = [not m.startswith(f"{NO_FACE}: next search") for m in messages]
    assert searched == [True, False, False, True]
