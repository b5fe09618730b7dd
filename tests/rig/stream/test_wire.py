"""The wire format: round trips bit for bit, and everything that isn't it is refused."""

import json

import numpy as np
import pytest

from rig.stream.wire import WIRE_VERSION, WireError, decode, encode, topic_of


def _scan_arrays(rng, h=6, w=8):
    xyz = rng.normal(800.0, 10.0, (h, w, 3)).astype(np.float32)
    xyz[0, 0] = np.nan
    return {"xyz": xyz, "texture": rng.uniform(0, 255, (h, w)).astype(np.float32),
            "quality": rng.uniform(0, 80, (h, w)).astype(np.float32)}


def _scan_meta(**extra):
    return {"set_index": 3, "host_time": 12.5, "ok": True, "timestamps": [0.0, 0.008333, 0.016667], **extra}


def test_scan_round_trip_is_bit_exact_and_keeps_meta():
    rng = np.random.default_rng(0)
    arrays = _scan_arrays(rng)
    frames = encode("scan", 7, _scan_meta(landmarks={"31": [1.0, 2.0, 800.0]}), arrays, time=100.25)
    assert frames[0] == b"facetrack/scan"
    header = json.loads(bytes(frames[1]))
    assert header["v"] == WIRE_VERSION and header["kind"] == "scan" and header["seq"] == 7
    assert [b["name"] for b in header["buffers"]] == ["xyz", "texture", "quality"]
    msg = decode([bytes(f) for f in frames])
    assert (msg.kind, msg.seq, msg.time) == ("scan", 7, 100.25)
    assert msg.meta["landmarks"] == {"31": [1.0, 2.0, 800.0]}
    assert msg.meta["timestamps"] == [0.0, 0.008333, 0.016667]
    for name, a in arrays.items():
        b = msg.arrays[name]
        assert b.dtype == a.dtype and b.shape == a.shape
        assert a.tobytes() == b.tobytes()  # bit for bit, NaN included
        assert not b.flags.writeable


def test_other_byte_orders_and_layouts_travel_as_values_and_the_caller_arrays_are_untouched():
    base = np.arange(24, dtype=np.float64).reshape(4, 6)
    big = base.astype(">f8")
    strided = base[:, ::2]  # not contiguous
    before = (big.copy(), strided.copy())
    msg = decode(encode("result", 0, {"set_index": 0, "host_time": 0.0, "failed": False, "residual_rms_mm": 0.1},
                        {"fine_vertices": np.zeros((2, 3), np.float32), "parameters": big[0],
                         "strided": strided, "flags": np.array([True, False])}))
    np.testing.assert_array_equal(msg.arrays["parameters"], base[0])
    assert msg.arrays["parameters"].dtype == np.dtype("<f8")
    np.testing.assert_array_equal(msg.arrays["strided"], base[:, ::2])
    assert msg.arrays["flags"].tolist() == [True, False]
    np.testing.assert_array_equal(big, before[0])
    np.testing.assert_array_equal(strided, before[1])


def test_nan_in_meta_travels_as_null():
    msg = decode(encode("result", 1, {"set_index": 0, "host_time": 0.0, "failed": True,
                                      "residual_rms_mm": float("nan")},
                        {"fine_vertices": np.zeros((0, 3), np.float32), "parameters": np.zeros(0)}))
    assert msg.meta["residual_rms_mm"] is None


def test_no_pickle_object_arrays_and_unknown_kinds_are_refused():
    with pytest.raises(WireError, match="dtype"):
        encode("heartbeat", 0, {"role": "x", "pid": 1}, {"objects": np.array([{"a": 1}], dtype=object)})
    with pytest.raises(WireError, match="kind"):
        encode("pickle", 0, {})
    with pytest.raises(WireError, match="set_index"):
        encode("scan", 0, {"host_time": 0.0, "ok": True}, _scan_arrays(np.random.default_rng(1)))


def _good():
    return [bytes(f) for f in encode("scan", 2, _scan_meta(), _scan_arrays(np.random.default_rng(2)))]


def _with_header(frames, **changes):
    header = json.loads(frames[1])
    header.update(changes)
    return [frames[0], json.dumps(header).encode(), *frames[2:]]


@pytest.mark.parametrize("mangle, words", [
    (lambda f: [b"other/scan", *f[1:]], "topic"),
    (lambda f: [b"facetrack/evil", *f[1:]], "topic"),
    (lambda f: [f[0], b"\xff\xfe not json", *f[2:]], "UTF-8 JSON"),
    (lambda f: [f[0], b"[1, 2]", *f[2:]], "JSON object"),
    (lambda f: _with_header(f, v=2), "version"),
    (lambda f: _with_header(f, kind="preview"), "doesn't match"),
    (lambda f: _with_header(f, seq=-1), "seq"),
    (lambda f: f[:-1], "describes 3 buffers"),
    (lambda f: [*f[:-1], f[-1][:-4]], "bytes"),
    (lambda f: _with_header(f, buffers=[{**json.loads(f[1])["buffers"][0], "dtype": "|O"},
                                        *json.loads(f[1])["buffers"][1:]]), "dtype"),
    (lambda f: _with_header(f, meta={"set_index": "3", "host_time": 1.0, "ok": True}), "set_index"),
    (lambda f: [f[0]], "topic, header"),
])
def test_malformed_and_foreign_messages_raise_wire_error(mangle, words):
    frames = _good()
    assert decode(frames).kind == "scan"
    with pytest.raises(WireError, match=words):
        decode(mangle(frames))


def test_a_scan_whose_arrays_disagree_in_shape_is_refused():
    rng = np.random.default_rng(3)
    arrays = _scan_arrays(rng)
    arrays["xyz"] = arrays["xyz"][..., :2].copy()
    with pytest.raises(WireError, match=r"\(H, W, 3\)"):
        decode(encode("scan", 0, _scan_meta(), arrays))


def test_topics_are_per_kind():
    assert topic_of("preview") == b"facetrack/preview"
    with pytest.raises(WireError):
        topic_of("nope")
