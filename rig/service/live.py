"""Live updates: from the pipeline's threads to the browsers' Server-Sent Event streams.

:class:`LiveHub` fans events out to subscribers (one bounded queue each, on the
service's event loop); a full queue drops its oldest event and counts it, so
a slow browser never holds up the pipeline. The latest event of each kind is
kept per session ("sticky"), so a browser that connects mid-run sees the
current preview, mesh and figures at once.

:class:`SessionSink` is the :class:`~rig.service.controller.LiveSink` a run
gets: it throttles (at most ``rates`` events per second of each kind),
encodes (JPEG previews, base64 float32 arrays) and publishes.

Event kinds and their ``data`` (JSON; the models of :mod:`rig.service.models`, and the OpenAPI
document's schema of ``GET /api/sessions/{name}/events``):

* ``session``: a :class:`~rig.service.models.Session`;
* ``status``: a :class:`~rig.service.models.Status`;
* ``preview``: ``{"frame", "width", "height", "jpeg"}`` (base64 JPEG of the fringe-free texture);
* ``cloud``: ``{"frame", "n", "points"}`` (base64 little-endian float32, (n, 3), mm);
* ``topology``: ``{"n_faces", "faces"}`` (base64 little-endian int32, (n_faces, 3));
* ``mesh``: ``{"frame", "n", "vertices", "residual_rms_mm", "inlier_fraction", "latency_ms"}``;
* ``message``: ``{"text", "time"}``.
"""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import threading
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Event", "LiveHub", "SessionSink", "DEFAULT_RATES"]

#: most events per second of each kind a session sends to the browsers
DEFAULT_RATES = {"preview": 10.0, "cloud": 4.0, "mesh": 4.0}
_STICKY = frozenset({"session", "status", "preview", "cloud", "topology", "mesh"})


@dataclass(frozen=True)
class Event:
    id: int
    kind: str
    data: str  # JSON text

    def encode(self) -> bytes:
        """The event in the text/event-stream format."""
        return f"id: {self.id}\nevent: {self.kind}\ndata: {self.data}\n\n".encode()


@dataclass(eq=False)
class Subscriber:
    session: str
    queue: asyncio.Queue
    dropped: int = 0


@dataclass
class LiveHub:
    """Thread-safe fan-out of session events to asyncio subscribers."""

    queue_size: int = 64
    _loop: asyncio.AbstractEventLoop | None = None
    _subs: dict = field(default_factory=dict)
    _sticky: dict = field(default_factory=dict)
    _ids: itertools.count = field(default_factory=lambda: itertools.count(1))
    _lock: threading.Lock = field(default_factory=threading.Lock)
    closed: bool = False

    def attach(self, loop: asyncio.AbstractEventLoop) -> None:
        """Deliver on ``loop`` (the service's event loop); call from the lifespan."""
        self._loop = loop
        self.closed = False

    def has_subscribers(self, session: str) -> bool:
        with self._lock:
            return bool(self._subs.get(session))

    def publish(self, session: str, kind: str, data: dict | str) -> None:
        """Send an event to the session's subscribers; callable from any thread, never blocks."""
        text = data if isinstance(data, str) else json.dumps(data, separators=(",", ":"), allow_nan=False)
        with self._lock:
            event = Event(next(self._ids), kind, text)
            if kind in _STICKY:
                self._sticky[(session, kind)] = event
            loop = self._loop
        if loop is None or self.closed or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._deliver, session, event)
        except RuntimeError:
            pass  # the loop closed between the check and the call: nobody is listening any more

    def forget_all(self) -> None:
        """Drop every session's sticky events (their sessions are gone)."""
        with self._lock:
            self._sticky.clear()

    def forget(self, session: str, kinds=("preview", "cloud", "topology", "mesh")) -> None:
        """Drop the sticky live data of a session (a new run starts)."""
        with self._lock:
            for kind in kinds:
                self._sticky.pop((session, kind), None)

    def _deliver(self, session: str, event: Event | None) -> None:
        for sub in list(self._subs.get(session, ())):
            self._put(sub, event)

    @staticmethod
    def _put(sub: Subscriber, event: Event | None) -> None:
        while True:
            try:
                sub.queue.put_nowait(event)
                return
            except asyncio.QueueFull:
                sub.queue.get_nowait()
                sub.dropped += 1

    def subscribe(self, session: str) -> Subscriber:
        """A new subscriber (on the event loop), primed with the session's sticky events."""
        sub = Subscriber(session, asyncio.Queue(self.queue_size))
        with self._lock:
            self._subs.setdefault(session, set()).add(sub)
            primed = sorted((e for (s, _), e in self._sticky.items() if s == session), key=lambda e: e.id)
        for event in primed:
            self._put(sub, event)
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        with self._lock:
            subs = self._subs.get(sub.session)
            if subs is not None:
                subs.discard(sub)
                if not subs:
                    del self._subs[sub.session]

    def close(self) -> None:
        """End every stream (service shutdown): each subscriber gets the end marker None."""
        self.closed = True
        loop = self._loop
        if loop is None or loop.is_closed():
            return

        def end():
            for subs in list(self._subs.values()):
                for sub in list(subs):
                    self._put(sub, None)

        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            end()
            return
        try:
            loop.call_soon_threadsafe(end)
        except RuntimeError:
            pass  # the loop is closed: no stream is left to end


def _b64(array: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")


class SessionSink:
    """The LiveSink of one run: throttles, encodes and publishes to the hub.

    Parameters
    ----------
    hub : LiveHub
    session : str
    rates : events per second per kind (``DEFAULT_RATES``)
    preview_width : px, previews are scaled down to at most this width
    max_cloud_points : the point cloud is subsampled to at most this many points
    """

    def __init__(self, hub: LiveHub, session: str, rates: dict | None = None, preview_width: int = 320,
                 max_cloud_points: int = 20000):
        self.hub = hub
        self.session = session
        self.rates = dict(DEFAULT_RATES if rates is None else rates)
        self.preview_width = int(preview_width)
        self.max_cloud_points = int(max_cloud_points)
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()
        self.sent = {"preview": 0, "cloud": 0, "mesh": 0, "topology": 0}
        self.meshes_received = 0

    def _due(self, kind: str, take: bool) -> bool:
        if not self.hub.has_subscribers(self.session):
            return False
        rate = self.rates.get(kind)
        now = time.monotonic()
        with self._lock:
            if rate and now - self._last.get(kind, -1e9) < 1.0 / rate:
                return False
            if take:
                self._last[kind] = now
        return True

    def wants(self, kind: str) -> bool:
        return self._due(kind, take=False)

    def preview(self, frame_index: int, texture: np.ndarray) -> None:
        if not self._due("preview", take=True):
            return
        import cv2

        image = np.asarray(texture)
        if image.ndim != 2:
            raise ValueError(f"texture: expected an (H, W) image, got shape {image.shape}")
        if image.dtype != np.uint8:
            image = np.clip(np.nan_to_num(image.astype(np.float32)), 0, 255).astype(np.uint8)
        h, w = image.shape
        if w > self.preview_width:
            h = max(1, round(h * self.preview_width / w))
            w = self.preview_width
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
        if not ok:
            return
        self.sent["preview"] += 1
        self.hub.publish(self.session, "preview", {"frame": int(frame_index), "width": w, "height": h,
                                                   "jpeg": base64.b64encode(jpeg.tobytes()).decode("ascii")})

    def cloud(self, frame_index: int, points: np.ndarray) -> None:
        if not self._due("cloud", take=True):
            return
        pts = np.asarray(points, np.float32).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) > self.max_cloud_points:
            pts = pts[:: int(np.ceil(len(pts) / self.max_cloud_points))]
        self.sent["cloud"] += 1
        self.hub.publish(self.session, "cloud", {"frame": int(frame_index), "n": int(len(pts)),
                                                 "points": _b64(pts, "<f4")})

    def topology(self, faces: np.ndarray) -> None:
        f = np.asarray(faces).reshape(-1, 3)
        self.sent["topology"] += 1
        self.hub.publish(self.session, "topology", {"n_faces": int(len(f)), "faces": _b64(f, "<i4")})

    def mesh(self, frame_index: int, vertices: np.ndarray, residual_rms_mm: float, inlier_fraction: float,
             latency_ms: float | None) -> None:
        self.meshes_received += 1
        if not self._due("mesh", take=True):
            return
        v = np.asarray(vertices, np.float32).reshape(-1, 3)
        if not np.isfinite(v).all():
            return  # a failed frame: keep showing the last good mesh

        def num(x):
            return None if x is None or not np.isfinite(x) else float(x)

        self.sent["mesh"] += 1
        self.hub.publish(self.session, "mesh", {
            "frame": int(frame_index), "n": int(len(v)), "vertices": _b64(v, "<f4"),
            "residual_rms_mm": num(residual_rms_mm), "inlier_fraction": num(inlier_fraction),
            "latency_ms": num(latency_ms)})

    def message(self, text: str) -> None:
        self.hub.publish(self.session, "message", {"text": str(text), "time": time.time()})
