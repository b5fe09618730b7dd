"""The tracking worker as a separate process: results back, malformed messages dropped, stop obeyed."""

import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import zmq

from rig.sim.subject import make_sequence
from rig.stream import EventReceiver, decode, encode
from tracker.worker import tracking_texture

ROOT = Path(__file__).resolve().parents[2]


def test_tracking_texture_scales_by_the_peak_on_valid_points():
    xyz = np.ones((2, 3, 3), np.float32)
    xyz[0, 0] = np.nan
    tex = np.array([[500.0, 50.0, 100.0], [25.0, 200.0, 0.0]], np.float32)
    out = tracking_texture(xyz, tex)
    expected = np.array([[np.nan, 0.25, 0.5], [0.125, 1.0, 0.0]], np.float32)
    np.testing.assert_array_equal(out, expected)
    with pytest.raises(ValueError, match="xyz, texture"):
        tracking_texture(xyz, tex[:, :2])


def _recv(rx, kind, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = rx.recv(0.2)
        if msg is not None and msg.kind == kind:
            return msg
    return None


def _scan_frames(seq, t, seq_no, landmarks=None):
    s = seq.scan(t)
    meta = {"set_index": t, "set_time": t / 40.0, "host_time": time.time(), "ok": True}
    if landmarks is not None:
        meta["landmarks"] = {str(k): v for k, v in landmarks.items()}
    # the direct-sampled texture is already in [0, 1]; the worker rescales by the peak
    xyz = np.ascontiguousarray(s.xyz)
    frames = encode("scan", seq_no, meta, {"xyz": xyz, "texture": np.nan_to_num(s.texture),
                                           "quality": np.ones(xyz.shape[:2], np.float32)})
    return frames, zlib.crc32(xyz.data) & 0xFFFFFFFF


def test_worker_tracks_drops_malformed_messages_goes_on_and_stops():
    seq = make_sequence("smile", 2, rng=3, period_frames=20)
    context = zmq.Context()
    router = context.socket(zmq.ROUTER)
    router.setsockopt(zmq.LINGER, 0)
    router.bind("tcp://127.0.0.1:*")
    rx = EventReceiver(context)
    worker = subprocess.Popen([sys.executable, "-m", "tracker.worker", "--scans",
                               router.getsockopt_string(zmq.LAST_ENDPOINT), "--results", rx.endpoint,
                               "--window", "2", "--heartbeat-s", "0.2", "--generation", "3"], cwd=ROOT)
    try:
        assert router.poll(30000), "the worker said nothing"
        identity, *hello = router.recv_multipart()
        hello = decode(hello)
        assert hello.meta["command"] == "hello" and hello.meta["credit"] == 2
        # two messages that aren't wire format: dropped and counted, the worker goes on
        router.send_multipart([identity, b"GET / HTTP/1.1"])
        router.send_multipart([identity, b"facetrack/scan", b'{"v": 99}', b"junk"])
        frames0, crc0 = _scan_frames(seq, 0, 0, landmarks=seq.landmarks(0))
        frames1, crc1 = _scan_frames(seq, 1, 1)
        router.send_multipart([identity, *frames0])
        router.send_multipart([identity, *frames1])
        results = [_recv(rx, "result", 120), _recv(rx, "result", 60)]
        assert all(r is not None for r in results)
        r0, r1 = results
        assert [r.meta["set_index"] for r in results] == [0, 1]
        assert r0.meta["init"] and not r1.meta["init"]
        assert [r.meta["scan_crc32"] for r in results] == [crc0, crc1]  # the scans arrived intact
        assert all(r.meta["generation"] == 3 for r in results)
        assert not r0.meta["failed"] and not r1.meta["failed"]
        assert r1.meta["residual_rms_mm"] < 0.5  # 0.2 mm scan noise
        assert r0.arrays["faces"].shape[1] == 3 and r0.arrays["faces"].max() < len(r0.arrays["fine_vertices"])
        # the tracked mesh follows the subject: landmarks on the tracked mesh vs the truth
        truth = np.array(list(seq.landmarks(1, numbers=(31, 37, 46, 49, 55)).values()))
        v = r1.arrays["fine_vertices"]
        nearest = np.min(np.linalg.norm(v[None, :, :] - truth[:, None, :], axis=2), axis=1)
        assert np.all(nearest < 2.0)
        # acks: one credit per finished scan, in order
        acks = []
        deadline = time.monotonic() + 10
        while len(acks) < 2 and time.monotonic() < deadline:
            if router.poll(500):
                ident, *body = router.recv_multipart()
                m = decode(body)
                if m.kind == "control" and m.meta["command"] == "credit":
                    acks += m.meta["ack"]
        assert acks == [0, 1]
        beat = None
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            beat = _recv(rx, "heartbeat", 1.0)
            if beat is not None and beat.meta["stats"]["tracked"] == 2:
                break
        assert beat is not None and beat.meta["role"] == "worker" and beat.meta["pid"] == worker.pid
        assert beat.meta["stats"]["malformed"] == 2 and beat.meta["stats"]["received"] == 2
        router.send_multipart([identity, *encode("control", 0, {"command": "stop"})])
        assert worker.wait(timeout=20) == 0
    finally:
        if worker.poll() is None:
            worker.kill()
        worker.wait(timeout=10)
        router.close(linger=0)
        rx.close()
        context.term()


@pytest.mark.parametrize("meta, sigma", [
    ({"landmarks": {"31": [0.0, 0.0, 600.0]}, "landmark_sigma_mm": 0.5}, 0.5),  # as given with them
    ({"landmarks": {"31": [0.0, 0.0, 600.0]}}, None),  # the tracker's default
])
def test_the_landmarks_error_given_with_them_reaches_the_first_fit(monkeypatch, meta, sigma):
    import tracker.registration.hierarchy as hierarchy
    from rig.stream.wire import Message
    from tracker.worker import ScanTracker

    seen = {}

    class FirstFit:
        def initialize(self, xyz, landmarks, texture, landmark_sigma_mm=None):
            seen.update(landmarks=landmarks, sigma=landmark_sigma_mm)
            raise hierarchy.LandmarkError("not fitted here")

    monkeypatch.setattr(hierarchy, "Tracker", FirstFit)
    worker = ScanTracker(0, 0.0, None, {"received": 0, "tracked": 0, "failed": 0})
    xyz = np.full((8, 8, 3), 600.0, np.float32)
    msg = Message(kind="scan", seq=0, time=0.0, arrays={"xyz": xyz, "texture": np.ones((8, 8), np.float32)},
                  meta={"set_index": 0, "set_time": 0.0, "host_time": 0.0, "ok": True, **meta})
    worker.result(msg)
    assert seen == {"landmarks": {31: [0.0, 0.0, 600.0]}, "sigma": sigma}
