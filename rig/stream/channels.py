"""The sockets of the stream: a lossless scan channel, a lossy preview channel, an event channel.

**Scans (lossless, credit-based).** :class:`ScanServer` (the decoder's side, a
ROUTER that binds) sends a scan only against a credit the worker gave:
:class:`ScanClient` (the tracking worker's side, a DEALER that connects)
says ``hello`` with a window of ``credit`` scans, and after each scan it has
finished sends ``credit`` 1 with an ``ack`` of that scan's ``seq``. So a slow
worker slows the decoder (:meth:`ScanServer.send_scan` waits: backpressure)
and nothing is dropped. The server keeps every scan until it is acked: when
a new worker says ``hello`` (the old one died), the session's first scan
(the one with the landmarks: the new worker initializes on it) and every
unacked scan go to it again, in order, before anything new. ROUTER_MANDATORY
is on: a scan can't vanish into a disconnected peer.

**Previews (lossy).** :class:`PreviewPublisher` (PUB) never blocks: a preview
is sent with NOBLOCK and a small high-water mark. PUB drops silently when a
subscriber is slow, so :class:`PreviewSubscriber` counts the drops from gaps
in the publisher's ``seq``.

**Events.** :class:`EventSender` (PUSH, connects) and :class:`EventReceiver`
(PULL, binds): results, heartbeats and the decoder process's reports to the
service. A PUSH blocks (up to a timeout) rather than drop.

Every receiver drops a message that isn't wire format (:class:`rig.stream.wire.WireError`),
counts it in ``malformed`` and goes on. Sockets are closed by ``close()`` or the context manager,
never in ``__del__``: with ``linger=0``, but for the senders whose last message must leave (an
:class:`EventSender`'s last result, a :class:`PreviewPublisher`'s last preview, a
:class:`ScanClient`'s last ack), which linger a bounded time.
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict, deque
from pathlib import Path
from typing import Mapping

import numpy as np
import zmq

from rig.stream.wire import Message, WireError, decode, encode, topic_of

__all__ = ["ScanServer", "ScanClient", "PreviewPublisher", "PreviewSubscriber", "EventSender", "EventReceiver",
           "HeartbeatThread", "ChannelClosed", "LOCALHOST"]

LOCALHOST = "tcp://127.0.0.1:*"


class ChannelClosed(RuntimeError):
    """The peer is gone or the wait was stopped."""


class _Owned:
    socket: zmq.Socket

    def close(self) -> None:
        if not self.socket.closed:
            self.socket.close(linger=0)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


def _endpoint(socket: zmq.Socket) -> str:
    return socket.getsockopt_string(zmq.LAST_ENDPOINT)


class ScanServer(_Owned):
    """The decoder's end of the lossless scan channel (ROUTER, binds).

    Parameters
    ----------
    context : zmq.Context
    endpoint : str, where to bind (default a free TCP port on 127.0.0.1)
    heartbeat_s : float, s, heartbeat period towards the worker

    Attributes
    ----------
    endpoint : str, the bound address (for the worker's ``--scans``)
    stats : dict of counters: sent, resent, acked, malformed, workers, heartbeats
    """

    def __init__(self, context: zmq.Context, endpoint: str = LOCALHOST, heartbeat_s: float = 0.5):
        self.socket = context.socket(zmq.ROUTER)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.ROUTER_MANDATORY, 1)
        self.socket.bind(endpoint)
        self.endpoint = _endpoint(self.socket)
        self.heartbeat_s = float(heartbeat_s)
        self._worker: bytes | None = None
        self._credit = 0
        self._seq = 0
        self._in_flight: OrderedDict[int, list] = OrderedDict()
        self._resend: deque[int] = deque()
        self._init_seq: int | None = None
        self._init_frames: list | None = None
        self._last_heartbeat = 0.0
        self.last_seen = 0.0
        self.stats = {"sent": 0, "resent": 0, "acked": 0, "malformed": 0, "workers": 0, "heartbeats": 0}

    @property
    def worker_connected(self) -> bool:
        return self._worker is not None

    @property
    def unacked(self) -> int:
        """Scans sent (or waiting to be sent again) that no worker has finished."""
        return len(self._in_flight)

    def _handle(self, frames: list) -> None:
        identity, body = frames[0], frames[1:]
        try:
            msg = decode(body)
        except WireError:
            self.stats["malformed"] += 1
            return
        self.last_seen = time.monotonic()
        if msg.kind == "heartbeat":
            return
        if msg.kind != "control":
            self.stats["malformed"] += 1
            return
        command = msg.meta.get("command")
        credit = msg.meta.get("credit", 0)
        if not isinstance(credit, int) or isinstance(credit, bool) or credit < 0:
            self.stats["malformed"] += 1
            return
        if command == "hello":
            if identity != self._worker:
                self.stats["workers"] += 1
                # a new worker: the session's first scan, then everything unacked, again
                order = list(self._in_flight)
                if self._init_seq is not None and self._init_seq not in self._in_flight:
                    order.insert(0, self._init_seq)
                self._resend = deque(order)
            self._worker = identity
            self._credit = credit
        elif command == "credit":
            if identity != self._worker:
                return  # a late word from a worker that was replaced
            acks = msg.meta.get("ack", [])
            for seq in acks if isinstance(acks, list) else []:
                if self._in_flight.pop(seq, None) is not None:
                    self.stats["acked"] += 1
            self._credit += credit
        else:
            self.stats["malformed"] += 1

    def poll(self, timeout_s: float = 0.0) -> None:
        """Handle what the worker said (waiting up to ``timeout_s``) and send a heartbeat when due."""
        if self.socket.poll(max(0, int(timeout_s * 1000)), zmq.POLLIN):
            while True:
                try:
                    frames = self.socket.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    break
                self._handle(frames)
        now = time.monotonic()
        if self._worker is not None and now - self._last_heartbeat >= self.heartbeat_s:
            self._last_heartbeat = now
            self._send_raw(encode("heartbeat", 0, {"role": "decoder", "pid": os.getpid()}))
            self.stats["heartbeats"] += 1

    def _send_raw(self, frames: list) -> bool:
        try:
            self.socket.send_multipart([self._worker, *frames])
            return True
        except zmq.ZMQError as exc:
            if exc.errno == zmq.EHOSTUNREACH:
                # the worker is gone: keep everything unacked for the next one
                self._worker = None
                self._credit = 0
                return False
            raise

    def _pump(self) -> None:
        """Send scans waiting to go again while there is credit."""
        while self._resend and self._credit > 0 and self._worker is not None:
            seq = self._resend[0]
            frames = self._in_flight.get(seq) if seq != self._init_seq else self._init_frames
            if frames is None:
                self._resend.popleft()
                continue
            if not self._send_raw(frames):
                return
            self._resend.popleft()
            self._credit -= 1
            self.stats["resent"] += 1

    def send_scan(self, meta: Mapping, arrays: Mapping[str, np.ndarray], *, init: bool = False,
                  stop=None, timeout_s: float | None = None) -> int:
        """Send one scan, waiting for the worker's credit (backpressure).

        Parameters
        ----------
        meta, arrays : the scan's fields (see :mod:`rig.stream.wire`)
        init : bool, this is the session's first scan (with the landmarks): a new worker gets it again
        stop : optional object with ``is_set()`` (a threading/multiprocessing Event): give up waiting when set
        timeout_s : optional limit on the wait, s

        Returns
        -------
        int, the scan's seq

        Raises
        ------
        ChannelClosed
            ``stop`` was set or ``timeout_s`` passed before the worker took it (the scan is not sent
            and not counted).
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            self._pump()
            if self._credit > 0 and self._worker is not None and not self._resend:
                break
            if stop is not None and stop.is_set():
                raise ChannelClosed("send_scan: stopped while waiting for the worker's credit")
            if deadline is not None and time.monotonic() > deadline:
                raise ChannelClosed(f"send_scan: no credit from a worker within {timeout_s} s")
            self.poll(0.05)
        seq = self._seq
        frames = encode("scan", seq, meta, arrays)  # after the wait: the header's t is when it left
        self._in_flight[seq] = frames
        if init:
            self._init_seq, self._init_frames = seq, frames
        if not self._send_raw(frames):
            self._resend.append(seq)  # the worker vanished right now: it goes to the next one
        else:
            self._credit -= 1
        self._seq += 1
        self.stats["sent"] += 1
        return seq

    def drain(self, stop=None, timeout_s: float | None = None) -> bool:
        """Wait until every scan sent is acked; True when done, False when stopped or timed out."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while self._in_flight:
            self._pump()
            if (stop is not None and stop.is_set()) or (deadline is not None and time.monotonic() > deadline):
                return False
            self.poll(0.05)
        return True

    def send_control(self, command: str, **meta) -> bool:
        """A control message to the current worker (e.g. ``stop``); False when there is none."""
        if self._worker is None:
            return False
        return self._send_raw(encode("control", 0, {"command": command, **meta}))


class ScanClient(_Owned):
    """The tracking worker's end of the lossless scan channel (DEALER, connects).

    Parameters
    ----------
    context : zmq.Context
    endpoint : str, the decoder's :attr:`ScanServer.endpoint`
    window : int >= 1, scans the decoder may send ahead of the worker

    Attributes
    ----------
    stats : dict: received, malformed, heartbeats
    last_seen : float, time.monotonic() of the last message from the decoder
    """

    def __init__(self, context: zmq.Context, endpoint: str, window: int = 2):
        if not isinstance(window, int) or window < 1:
            raise ValueError(f"window: expected an int >= 1, got {window!r}")
        self.socket = context.socket(zmq.DEALER)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.connect(endpoint)
        self.window = window
        self.last_seen = time.monotonic()
        self.stats = {"received": 0, "malformed": 0, "heartbeats": 0}
        self._send_control("hello", credit=window)

    def _send_control(self, command: str, **meta) -> None:
        self.socket.send_multipart(encode("control", 0, {"command": command, **meta}))

    def recv(self, timeout_s: float) -> Message | None:
        """The next scan or control message, or None after ``timeout_s``.

        Heartbeats are noted (``last_seen``); a malformed or foreign message is dropped and counted.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if not self.socket.poll(max(0, int(left * 1000)), zmq.POLLIN):
                return None
            frames = self.socket.recv_multipart(copy=False)
            try:
                msg = decode(frames)
            except WireError:
                self.stats["malformed"] += 1
                continue
            self.last_seen = time.monotonic()
            if msg.kind == "heartbeat":
                self.stats["heartbeats"] += 1
                continue
            if msg.kind not in ("scan", "control"):
                self.stats["malformed"] += 1
                continue
            if msg.kind == "scan":
                self.stats["received"] += 1
            return msg

    def ack(self, seq: int) -> None:
        """The scan ``seq`` is finished: one more may come."""
        self._send_control("credit", credit=1, ack=[int(seq)])

    def close(self, linger_s: float = 1.0) -> None:
        """Close, giving the last acks up to ``linger_s`` to leave (the context's term waits that long at most).

        With no linger a worker that acks its last scan and exits at once drops that ack, and the
        decoder waits for it in vain (it would send the scan again to the next worker).
        """
        if not self.socket.closed:
            self.socket.close(linger=max(0, int(linger_s * 1000)))


class PreviewPublisher(_Owned):
    """Lossy previews (PUB, connects to the subscriber; never blocks).

    Attributes
    ----------
    stats : dict: published, dropped (refused by the socket at once)
    """

    #: ms a closing publisher goes on sending what it queued: the session's last preview leaves before the
    #: decoder process does (a subscriber that is gone holds the close up no longer than this)
    LINGER_MS = 1000

    def __init__(self, context: zmq.Context, endpoint: str, hwm: int = 4):
        self.socket = context.socket(zmq.PUB)
        self.socket.setsockopt(zmq.LINGER, self.LINGER_MS)
        self.socket.setsockopt(zmq.SNDHWM, int(hwm))
        self.socket.connect(endpoint)
        self._seq = 0
        self.stats = {"published": 0, "dropped": 0}

    @property
    def made(self) -> int:
        """Previews made so far, published or dropped (the next one's ``seq``)."""
        return self._seq

    def close(self) -> None:
        """Close, sending what is queued for up to :attr:`LINGER_MS`."""
        if not self.socket.closed:
            self.socket.close(linger=self.LINGER_MS)

    def publish(self, meta: Mapping, arrays: Mapping[str, np.ndarray]) -> None:
        frames = encode("preview", self._seq, meta, arrays)
        self._seq += 1
        try:
            self.socket.send_multipart(frames, zmq.NOBLOCK)
            self.stats["published"] += 1
        except zmq.Again:
            self.stats["dropped"] += 1


class PreviewSubscriber(_Owned):
    """The service's end of the previews (SUB, binds).

    Attributes
    ----------
    endpoint : str
    stats : dict: received, dropped (gaps in the publisher's seq, which counts from 0: previews lost on the
        way, at either socket's high-water mark), malformed
    """

    def __init__(self, context: zmq.Context, endpoint: str = LOCALHOST, hwm: int = 4):
        self.socket = context.socket(zmq.SUB)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.RCVHWM, int(hwm))
        self.socket.setsockopt(zmq.SUBSCRIBE, topic_of("preview"))
        self.socket.bind(endpoint)
        self.endpoint = _endpoint(self.socket)
        self._last: int | None = None
        self.stats = {"received": 0, "dropped": 0, "malformed": 0}

    def recv(self, timeout_s: float = 0.0) -> Message | None:
        msg = _receive(self.socket, self.stats, timeout_s)
        if msg is None:
            return None
        if msg.kind != "preview":
            self.stats["malformed"] += 1
            return None
        # a publisher numbers its previews from 0: a gap (or a first seq above 0) is previews lost on the
        # way; a seq not above the last one is a new publisher (restarted), numbering from 0 again
        last = -1 if self._last is None or msg.seq <= self._last else self._last
        self.stats["dropped"] += msg.seq - last - 1
        self._last = msg.seq
        self.stats["received"] += 1
        return msg

    def outstanding(self, made: int) -> int:
        """Of a publisher's ``made`` previews (:attr:`PreviewPublisher.made`), those neither received nor
        counted as dropped: still on their way."""
        return max(0, int(made) - (0 if self._last is None else self._last + 1))

    def give_up(self, made: int) -> None:
        """Count the previews still outstanding of ``made`` as dropped (their publisher is gone)."""
        self.stats["dropped"] += self.outstanding(made)
        if made:
            self._last = max(int(made) - 1, -1 if self._last is None else self._last)


def _receive(socket: zmq.Socket, stats: dict, timeout_s: float) -> Message | None:
    """The next message on ``socket`` within ``timeout_s``; None when none came, or when it wasn't in the
    wire format (dropped, counted in ``stats["malformed"]``)."""
    if not socket.poll(max(0, int(timeout_s * 1000)), zmq.POLLIN):
        return None
    frames = socket.recv_multipart(copy=False)
    try:
        return decode(frames)
    except WireError:
        stats["malformed"] += 1
        return None


class EventSender(_Owned):
    """Results, heartbeats and reports towards the service (PUSH, connects; blocks rather than drop)."""

    def __init__(self, context: zmq.Context, endpoint: str, timeout_s: float = 10.0, hwm: int = 64):
        self.socket = context.socket(zmq.PUSH)
        # a worker's last result must leave before its process does (but not hold an exit up for long)
        self.socket.setsockopt(zmq.LINGER, 2000)
        self.socket.setsockopt(zmq.SNDHWM, int(hwm))
        self.socket.setsockopt(zmq.SNDTIMEO, int(timeout_s * 1000))
        self.socket.connect(endpoint)
        self._seq = 0

    def send(self, kind: str, meta: Mapping, arrays: Mapping[str, np.ndarray] | None = None) -> None:
        """Send one message; raises :class:`ChannelClosed` when the service doesn't take it within the timeout."""
        frames = encode(kind, self._seq, meta, arrays)
        self._seq += 1
        try:
            self.socket.send_multipart(frames)
        except zmq.Again as exc:
            raise ChannelClosed(f"events: the service took no message for {self.socket.getsockopt(zmq.SNDTIMEO)} ms") from exc


class EventReceiver(_Owned):
    """The service's end of the events (PULL, binds).

    Attributes
    ----------
    endpoint : str
    stats : dict: received, malformed
    """

    def __init__(self, context: zmq.Context, endpoint: str = LOCALHOST):
        self.socket = context.socket(zmq.PULL)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.bind(endpoint)
        self.endpoint = _endpoint(self.socket)
        self.stats = {"received": 0, "malformed": 0}

    def recv(self, timeout_s: float = 0.0) -> Message | None:
        """The next message (None after ``timeout_s``, or when one was malformed: dropped and counted)."""
        msg = _receive(self.socket, self.stats, timeout_s)
        if msg is not None:
            self.stats["received"] += 1
        return msg


def process_alive(pid: int | None) -> bool:
    """Whether process ``pid`` (a peer's parent: the service, say) still runs; True for None or pid <= 1
    (nothing to watch).

    A process that was killed but not yet reaped by its own parent (a zombie) is gone: it still answers
    ``kill(pid, 0)``, and a child that trusted that would outlive it (and capture on, for hours)."""
    if pid is None or pid <= 1 or os.getppid() == pid:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return not _is_zombie(pid)


def _is_zombie(pid: int) -> bool:
    """Whether ``pid`` has exited and waits to be reaped (Linux ``/proc``; False where it can't tell)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rfind(")") + 1:].split()[:1] == ["Z"]


class HeartbeatThread:
    """A thread that sends a ``heartbeat`` (with live stats) every ``period_s`` on its own PUSH socket.

    It beats while the owner's thread is busy (tracking a frame, waiting for credit). Use as a
    context manager, or ``start()`` / ``stop()``.

    Parameters
    ----------
    context : zmq.Context
    endpoint : str, the service's EventReceiver endpoint
    role : str, "worker" or "decoder"
    period_s : float, s
    stats : callable returning a dict of numbers (called from the thread; keep it cheap)
    """

    def __init__(self, context: zmq.Context, endpoint: str, role: str, period_s: float = 0.5, stats=None):
        import threading

        self._context, self._endpoint, self.role = context, endpoint, role
        self.period_s = float(period_s)
        self._stats = stats if stats is not None else dict
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{role}-heartbeat", daemon=True)

    def _run(self) -> None:
        with EventSender(self._context, self._endpoint, timeout_s=max(1.0, 4 * self.period_s)) as sender:
            while not self._stop.is_set():
                try:
                    sender.send("heartbeat", {"role": self.role, "pid": os.getpid(), "stats": dict(self._stats())})
                except ChannelClosed:
                    pass  # the service is busy or gone: the owner notices that on its own channel
                self._stop.wait(self.period_s)

    def start(self) -> "HeartbeatThread":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, exc_type, exc, tb) -> None:
        self.stop()
