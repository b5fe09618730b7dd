"""The wire format of facetrack's ZeroMQ stream (DESIGN.md, "Wire format").

Every message is one multipart ZeroMQ message::

    [topic, header, buffer_0, buffer_1, ...]

``topic``
    ASCII bytes ``b"facetrack/<kind>"`` (a SUB socket filters on it).
``header``
    one UTF-8 JSON object (at most 64 KiB)::

        {"v": 1,                      # format version (this module writes and reads 1)
         "kind": "scan",              # scan | preview | result | heartbeat | control
         "seq": 17,                   # sender's message counter, per socket, from 0
         "t": 1765752000.123,         # time.time() when the message was made, s
         "meta": {...},               # the kind's fields (below), plain JSON
         "buffers": [{"name": "xyz", "dtype": "<f4", "shape": [480, 640, 3]}, ...]}

``buffer_k``
    the raw bytes of array ``k``: C order, the dtype's byte order as named
    (little-endian, ``"<f4"``; ``"|u1"`` and ``"|b1"`` for one-byte types).
    Allowed dtypes: ``|b1 |u1 <u2 <u4 <i4 <i8 <f2 <f4 <f8``; at most 4 dimensions
    and 32 buffers. Nothing is pickled; a receiver reads the arrays in place
    (``np.frombuffer``, read-only).

Kinds and their fields (``meta`` keys; arrays by name):

``scan`` (decoder -> tracking worker, lossless)
    meta: ``set_index`` int, ``set_time`` float s (device clock, mean exposure
    start of the set), ``host_time`` float s (``time.time()`` when the set's
    newest camera frame arrived: the latency reference), ``trigger_indices``
    list of int, ``timestamps`` list of float s, ``ok`` bool (the decoder made a
    point cloud), ``n_points`` int, ``decode_ms`` float, and on the first scan
    of a session ``landmarks`` (iBUG number as a string -> [x, y, z] mm: the
    tracker initializes on it). Arrays: ``xyz`` (H, W, 3) float32 mm, camera
    frame, NaN where invalid; ``texture`` (H, W) float32 DN; ``quality``
    (H, W) float32 DN (fringe modulation, 0 where invalid).
``preview`` (decoder -> service, lossy)
    meta: ``set_index``, ``host_time``, ``n_points``; arrays ``texture``
    (h, w) uint8, the fringe-free texture, downsampled.
``result`` (tracking worker -> service)
    meta: ``set_index``, ``set_time``, ``host_time`` (copied from the scan),
    ``frame`` int (the tracker's frame counter), ``generation`` int (the
    worker's restart count), ``residual_rms_mm``, ``inlier_fraction``,
    ``failed``, ``recovered``, ``message``, ``timing_ms`` {stage: ms},
    ``scan_crc32`` int (CRC-32 of the received ``xyz`` bytes), ``init`` bool.
    Arrays: ``fine_vertices`` (N, 3) float32 mm, ``coarse_vertices`` (Nc, 3)
    float32, ``parameters`` (P,) float64, ``rotation`` (3, 3) float64,
    ``translation`` (3,) float64, and on a worker's first result ``faces``
    (F, 3) int32 (meta ``parameter_names`` too).
``heartbeat`` (any process -> its peer)
    meta: ``role`` str, ``pid`` int, ``stats`` {name: number}.
``control``
    meta: ``command``: ``hello`` (worker -> decoder: a new worker, with
    ``credit`` n), ``credit`` (worker -> decoder: ``credit`` more scans may
    come; ``ack`` the scan seqs it has finished), ``stop`` (no more scans),
    and ``ready`` / ``done`` / ``stats`` / ``error`` (decoder process ->
    service).

Anything else (another topic, a header that isn't such JSON, another
version, buffers that don't match the header) raises :class:`WireError`;
the receivers drop such a message, count it and go on.
"""

from __future__ import annotations

import json
import math
import time as _time
from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping, Sequence

import numpy as np

__all__ = ["WIRE_VERSION", "KINDS", "TOPIC_PREFIX", "WireError", "Message", "encode", "decode", "topic_of",
           "DTYPES"]

WIRE_VERSION = 1
KINDS = ("scan", "preview", "result", "heartbeat", "control")
TOPIC_PREFIX = b"facetrack/"
DTYPES = frozenset({"|b1", "|u1", "<u2", "<u4", "<i4", "<i8", "<f2", "<f4", "<f8"})
MAX_HEADER_BYTES = 65536
MAX_BUFFERS = 32
MAX_NDIM = 4

#: required meta fields of each kind and their JSON types
_REQUIRED = {
    "scan": {"set_index": int, "host_time": (int, float), "ok": bool},
    "preview": {"set_index": int},
    "result": {"set_index": int, "host_time": (int, float), "failed": bool, "residual_rms_mm": (int, float, type(None))},
    "heartbeat": {"role": str, "pid": int},
    "control": {"command": str},
}
#: required arrays of each kind: name -> (ndim, allowed dtypes)
_ARRAYS = {
    "scan": {"xyz": (3, {"<f4"}), "texture": (2, {"<f4"}), "quality": (2, {"<f4"})},
    "preview": {"texture": (2, {"|u1"})},
    "result": {"fine_vertices": (2, {"<f4"}), "parameters": (1, {"<f8"})},
    "heartbeat": {},
    "control": {},
}


class WireError(ValueError):
    """A message that is not facetrack wire format (malformed, foreign or of another version)."""


@dataclass(frozen=True, eq=False)
class Message:
    """One decoded message.

    Attributes
    ----------
    kind : str, one of :data:`KINDS`
    seq : int, the sender's message counter
    time : float, s, ``time.time()`` when it was made
    meta : Mapping, the kind's fields (read-only)
    arrays : Mapping[str, np.ndarray], read-only views on the received buffers
    """

    kind: str
    seq: int
    time: float
    meta: Mapping
    arrays: Mapping


def topic_of(kind: str) -> bytes:
    """The topic frame of a kind, ``b"facetrack/<kind>"``."""
    if kind not in KINDS:
        raise WireError(f"kind: expected one of {KINDS}, got {kind!r}")
    return TOPIC_PREFIX + kind.encode("ascii")


def _dtype_name(dtype: np.dtype) -> str:
    d = np.dtype(dtype)
    if d.byteorder == ">" or (d.byteorder == "=" and not np.little_endian):
        d = d.newbyteorder("<")
    name = d.str
    if name not in DTYPES:
        raise WireError(f"arrays: dtype {np.dtype(dtype)} can't travel: expected one of {sorted(DTYPES)}")
    return name


def _json_default(value):
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray) and value.size <= 4096:
        return value.tolist()
    raise TypeError(f"meta: {type(value).__name__} is not JSON data")


def _clean(value):
    """JSON can't carry NaN/inf: they travel as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def encode(kind: str, seq: int, meta: Mapping | None = None, arrays: Mapping[str, np.ndarray] | None = None,
           time: float | None = None) -> list:
    """Serialize one message into its frames (serialize first, then one ``send_multipart``).

    Parameters
    ----------
    kind : one of :data:`KINDS`
    seq : int >= 0, the sender's message counter
    meta : the kind's fields (JSON data; NaN and inf become null)
    arrays : name -> array (any shape up to 4-D, a dtype of :data:`DTYPES`); made
        C-contiguous little-endian (a copy only where needed; the caller's arrays are not changed)
    time : float, s (default ``time.time()``)

    Returns
    -------
    list of frames: ``[topic bytes, header bytes, buffer, ...]`` (buffers are memoryviews
    of contiguous arrays, sent without another copy).

    Raises
    ------
    WireError
        Unknown kind, missing required fields or arrays, an array that can't travel.
    """
    topic = topic_of(kind)
    if not isinstance(seq, (int, np.integer)) or isinstance(seq, bool) or seq < 0:
        raise WireError(f"seq: expected an int >= 0, got {seq!r}")
    meta = {} if meta is None else dict(meta)
    arrays = {} if arrays is None else dict(arrays)
    if len(arrays) > MAX_BUFFERS:
        raise WireError(f"arrays: expected at most {MAX_BUFFERS} arrays, got {len(arrays)}")
    descs, bufs = [], []
    for name, arr in arrays.items():
        if not isinstance(name, str) or not name:
            raise WireError(f"arrays: expected non-empty str names, got {name!r}")
        a = np.asarray(arr)
        if a.ndim > MAX_NDIM:
            raise WireError(f"arrays[{name!r}]: expected at most {MAX_NDIM} dimensions, got shape {a.shape}")
        dt = _dtype_name(a.dtype)
        a = np.ascontiguousarray(a, dtype=np.dtype(dt))
        descs.append({"name": name, "dtype": dt, "shape": list(a.shape)})
        bufs.append(memoryview(a).cast("B") if a.size else b"")
    header = {"v": WIRE_VERSION, "kind": kind, "seq": int(seq), "t": float(_time.time() if time is None else time),
              "meta": _clean(meta), "buffers": descs}
    _check_meta(kind, header["meta"], {d["name"]: (len(d["shape"]), d["dtype"]) for d in descs})
    try:
        text = json.dumps(header, separators=(",", ":"), default=_json_default, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise WireError(f"meta: expected JSON data, {exc}") from exc
    data = text.encode("utf-8")
    if len(data) > MAX_HEADER_BYTES:
        raise WireError(f"meta: the header is {len(data)} bytes, expected at most {MAX_HEADER_BYTES}")
    return [topic, data, *bufs]


def _check_meta(kind: str, meta, arrays: Mapping[str, tuple[int, str]]) -> None:
    if not isinstance(meta, dict):
        raise WireError(f"header: meta: expected a JSON object, got {type(meta).__name__}")
    for key, typ in _REQUIRED[kind].items():
        if key not in meta:
            raise WireError(f"header: a {kind} message needs meta {key!r}, got keys {sorted(meta)}")
        value = meta[key]
        if not isinstance(value, typ) or (isinstance(value, bool) and typ in (int, (int, float))):
            raise WireError(f"header: meta {key!r} of a {kind} message: expected {typ}, got {value!r}")
    for name, (ndim, dtypes) in _ARRAYS[kind].items():
        if name not in arrays:
            raise WireError(f"buffers: a {kind} message needs the array {name!r}, got {sorted(arrays)}")
        if arrays[name][0] != ndim or arrays[name][1] not in dtypes:
            raise WireError(f"buffers: {kind} array {name!r}: expected {ndim}-D {sorted(dtypes)}, "
                            f"got {arrays[name][0]}-D {arrays[name][1]}")


def _frame_bytes(frame):
    """A frame as a buffer (bytes, memoryview or zmq.Frame)."""
    buf = getattr(frame, "buffer", frame)
    try:
        return memoryview(buf)
    except TypeError as exc:
        raise WireError(f"frames: expected bytes-like frames, got {type(frame).__name__}") from exc


def decode(frames: Sequence) -> Message:
    """Parse the frames of one received message.

    Parameters
    ----------
    frames : sequence of bytes, memoryview or zmq.Frame (``recv_multipart(copy=False)``)

    Returns
    -------
    Message (its arrays are read-only views on the frames: no copy)

    Raises
    ------
    WireError
        Not facetrack wire format: too few frames, a foreign topic, a header that is
        not UTF-8 JSON of this version, a topic and header of different kinds, fields
        missing, buffers whose number, size or dtype disagree with the header.
    """
    if not isinstance(frames, (list, tuple)) or len(frames) < 2:
        raise WireError(f"frames: expected [topic, header, *buffers], got {len(frames) if hasattr(frames, '__len__') else frames!r} frames")
    topic = bytes(_frame_bytes(frames[0]))
    if not topic.startswith(TOPIC_PREFIX):
        raise WireError(f"topic: expected {TOPIC_PREFIX!r}<kind>, got {topic[:40]!r}")
    kind = topic[len(TOPIC_PREFIX):].decode("ascii", errors="replace")
    if kind not in KINDS:
        raise WireError(f"topic: expected a kind of {KINDS}, got {kind!r}")
    raw = _frame_bytes(frames[1])
    if raw.nbytes > MAX_HEADER_BYTES:
        raise WireError(f"header: {raw.nbytes} bytes, expected at most {MAX_HEADER_BYTES}")
    try:
        header = json.loads(bytes(raw).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError(f"header: expected UTF-8 JSON, {exc}") from exc
    if not isinstance(header, dict):
        raise WireError(f"header: expected a JSON object, got {type(header).__name__}")
    version = header.get("v")
    if version != WIRE_VERSION:
        raise WireError(f"header: expected format version {WIRE_VERSION}, got {version!r}")
    if header.get("kind") != kind:
        raise WireError(f"header: kind {header.get('kind')!r} doesn't match the topic's {kind!r}")
    seq = header.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        raise WireError(f"header: seq: expected an int >= 0, got {seq!r}")
    t = header.get("t")
    if not isinstance(t, (int, float)) or isinstance(t, bool):
        raise WireError(f"header: t: expected a time in s, got {t!r}")
    descs = header.get("buffers")
    if not isinstance(descs, list) or len(descs) > MAX_BUFFERS:
        raise WireError(f"header: buffers: expected a list of at most {MAX_BUFFERS} descriptions, got {descs!r:.80}")
    if len(descs) != len(frames) - 2:
        raise WireError(f"buffers: the header describes {len(descs)} buffers, the message has {len(frames) - 2}")
    arrays = {}
    for k, d in enumerate(descs):
        if not isinstance(d, dict):
            raise WireError(f"header: buffers[{k}]: expected an object, got {d!r:.60}")
        name, dt, shape = d.get("name"), d.get("dtype"), d.get("shape")
        if not isinstance(name, str) or not name or name in arrays:
            raise WireError(f"header: buffers[{k}]: expected a new non-empty name, got {name!r}")
        if dt not in DTYPES:
            raise WireError(f"header: buffers[{k}] ({name}): dtype expected one of {sorted(DTYPES)}, got {dt!r}")
        if (not isinstance(shape, list) or len(shape) > MAX_NDIM
                or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
            raise WireError(f"header: buffers[{k}] ({name}): shape expected up to {MAX_NDIM} sizes >= 0, got {shape!r}")
        dtype = np.dtype(dt)
        buf = _frame_bytes(frames[k + 2])
        expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if buf.nbytes != expected:
            raise WireError(f"buffers[{k}] ({name}): expected {expected} bytes for {dt} {tuple(shape)}, "
                            f"got {buf.nbytes}")
        a = np.frombuffer(buf, dtype=dtype).reshape(shape) if expected else np.zeros(shape, dtype)
        a.flags.writeable = False
        arrays[name] = a
    meta = header.get("meta", {})
    _check_meta(kind, meta, {n: (a.ndim, a.dtype.str) for n, a in arrays.items()})
    if kind == "scan":
        xyz = arrays["xyz"]
        if xyz.shape[2] != 3 or arrays["texture"].shape != xyz.shape[:2] or arrays["quality"].shape != xyz.shape[:2]:
            raise WireError(f"buffers: a scan needs xyz (H, W, 3) and texture, quality (H, W), got "
                            f"{xyz.shape}, {arrays['texture'].shape}, {arrays['quality'].shape}")
    elif kind == "result" and arrays["fine_vertices"].shape[1:] != (3,):
        raise WireError(f"buffers: fine_vertices: expected (N, 3), got {arrays['fine_vertices'].shape}")
    return Message(kind=kind, seq=seq, time=float(t), meta=MappingProxyType(meta),
                   arrays=MappingProxyType(arrays))
