"""The channels between real processes: backpressure without loss, resend to a new worker, counted drops."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from rig.stream import EventReceiver, PreviewPublisher, PreviewSubscriber, ScanServer, encode

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture
def peers():
    """Start peer processes (``peers(role, *args)``); every one is killed and reaped afterwards."""
    started = []

    def start(*args):
        p = subprocess.Popen([sys.executable, "-m", "tests.rig.stream._peer", *map(str, args)], cwd=ROOT,
                             stdout=subprocess.PIPE, text=True)
        started.append(p)
        return p

    yield start
    for p in started:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=10)
        p.stdout.close()


def _scan(k, h=48, w=64):
    xyz = np.full((h, w, 3), float(k), np.float32)
    return ({"set_index": k, "host_time": time.time(), "ok": True},
            {"xyz": xyz, "texture": np.zeros((h, w), np.float32), "quality": np.zeros((h, w), np.float32)})


@pytest.fixture
def context():
    ctx = zmq.Context()
    yield ctx
    ctx.term()


def test_a_slow_worker_slows_the_sender_and_gets_every_scan_in_order(context, peers):
    n, delay, window = 10, 0.15, 2
    with ScanServer(context) as server:
        peer = peers("consume", server.endpoint, n, delay)
        try:
            t_send = []
            t0 = time.monotonic()
            for k in range(n):
                meta, arrays = _scan(k)
                server.send_scan(meta, arrays, init=(k == 0), timeout_s=30)
                t_send.append(time.monotonic() - t0)
            assert server.drain(timeout_s=30)
            out, _ = peer.communicate(timeout=30)
        finally:
            peer.kill()
    lines = [tuple(map(int, line.split())) for line in out.strip().splitlines()]
    assert lines == [(k, k) for k in range(n)]  # every scan, once, in order
    # backpressure: scan k can only go once the worker has finished k - window of them
    for k in range(window, n):
        assert t_send[k] >= (k - window + 1) * delay * 0.9
    assert server.stats["sent"] == n and server.stats["acked"] == n and server.unacked == 0
    assert server.stats["resent"] == 0


def test_a_new_worker_gets_the_first_scan_and_every_unacked_scan_again(context, peers):
    with ScanServer(context) as server:
        first = peers("hold", server.endpoint, 2)
        try:
            for k in range(2):
                server.send_scan(*_scan(k), init=(k == 0), timeout_s=30)
            got = [first.stdout.readline().split() for _ in range(2)]
            assert [int(g[1]) for g in got] == [0, 1]
            first.send_signal(signal.SIGKILL)
            first.wait(timeout=10)
            # the worker died holding scans 0 and 1; the next one gets them, then scan 2
            second = peers("consume", server.endpoint, 3, 0.0)
            server.send_scan(*_scan(2), timeout_s=30)
            assert server.drain(timeout_s=30)
            out, _ = second.communicate(timeout=30)
        finally:
            first.kill()
    assert [int(line.split()[1]) for line in out.strip().splitlines()] == [0, 1, 2]
    assert server.stats["workers"] == 2 and server.stats["resent"] == 2 and server.unacked == 0


def test_the_init_scan_goes_again_to_a_new_worker_even_when_acked(context, peers):
    with ScanServer(context) as server:
        first = peers("consume", server.endpoint, 1, 0.0)
        server.send_scan(*_scan(0), init=True, timeout_s=30)
        assert server.drain(timeout_s=30)
        first.communicate(timeout=30)
        second = peers("consume", server.endpoint, 2, 0.0)
        try:
            server.send_scan(*_scan(1), timeout_s=30)
            assert server.drain(timeout_s=30)
            out, _ = second.communicate(timeout=30)
        finally:
            second.kill()
    assert [int(line.split()[1]) for line in out.strip().splitlines()] == [0, 1]


def test_preview_drops_are_counted_from_sequence_gaps(context, peers):
    n = 300
    with PreviewSubscriber(context, hwm=2) as sub:
        peer = peers("publish", sub.endpoint, n)
        try:
            assert peer.stdout.readline().strip() == "sent"  # the publisher sent everything while nobody read
            seen = []
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                msg = sub.recv(0.5)
                if msg is not None:
                    seen.append(msg.seq)
                    if msg.meta["set_index"] == n:
                        break
        finally:
            peer.kill()
    assert seen and seen[-1] == n
    assert sub.stats["dropped"] > 0  # a slow subscriber loses previews...
    assert sub.stats["received"] + sub.stats["dropped"] == n + 1  # ...and every loss is counted (seq 0..n)
    assert seen == sorted(seen)


def _subscribed(sub, pub, timeout_s: float = 20.0) -> None:
    """Publish probes (``set_index`` -1) until one arrives: the subscription has reached the publisher."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pub.publish({"set_index": -1}, {"texture": np.zeros((1, 1), np.uint8)})
        if sub.recv(0.05) is not None:
            return
    raise AssertionError("the subscription never reached the publisher")


def test_a_publisher_that_exits_at_once_still_delivers_its_last_previews(context):
    # The decoder process publishes a session's last previews and exits: they must leave before it does.
    n = 2  # within the publisher's high-water mark (4): none dropped there
    with PreviewSubscriber(context) as sub:
        peer = subprocess.Popen([sys.executable, "-m", "tests.rig.stream._peer", "last", sub.endpoint, str(n)],
                                cwd=ROOT, stdin=subprocess.PIPE)
        try:
            got = []
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and sub.recv(0.1) is None:  # a probe: the subscription is there
                pass
            peer.stdin.write(b"go\n")
            peer.stdin.close()
            assert peer.wait(timeout=30) == 0
            while len(got) < n and time.monotonic() < deadline:
                msg = sub.recv(0.1)
                if msg is not None and msg.meta["set_index"] >= 0:
                    got.append(msg.meta["set_index"])
        finally:
            if peer.poll() is None:
                peer.kill()
            peer.wait(timeout=10)
    assert got == list(range(n))


def test_previews_that_never_come_are_counted_as_dropped(context):
    # The subscriber knows how many previews its publisher made (the decoder's "done" says so); those still
    # outstanding when it gives up are drops, so received + dropped is every preview made.
    with PreviewSubscriber(context) as sub:
        pub = PreviewPublisher(context, sub.endpoint)
        _subscribed(sub, pub)
        while sub.recv(0.2) is not None:  # the other probes
            pass
        assert sub.outstanding(pub.made) == 0
        made = pub.made + 3  # three more made that will never arrive (lost on the way)
        pub.close()
        assert sub.outstanding(made) == 3
        before = sub.stats["received"] + sub.stats["dropped"]
        sub.give_up(made)
        assert sub.outstanding(made) == 0 and sub.stats["received"] + sub.stats["dropped"] == before + 3 == made


def test_a_malformed_event_is_dropped_and_counted_and_the_next_one_arrives(context):
    with EventReceiver(context) as rx:
        push = context.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 0)
        push.connect(rx.endpoint)
        try:
            push.send_multipart([b"garbage"])
            push.send_multipart([b"facetrack/heartbeat", b"{not json"])
            push.send_multipart(encode("heartbeat", 5, {"role": "worker", "pid": os.getpid()}))
            got = None
            deadline = time.monotonic() + 10
            while got is None and time.monotonic() < deadline:
                got = rx.recv(0.5)
        finally:
            push.close(linger=0)
    assert got is not None and got.kind == "heartbeat" and got.seq == 5
    assert rx.stats["malformed"] == 2


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc to see a zombie")
def test_a_killed_parent_not_yet_reaped_counts_as_gone():
    """A service killed with SIGKILL stays a zombie until its own parent reaps it; it still answers
    kill(pid, 0). Its decoder process must see it gone, or it captures on as an orphan."""
    from rig.stream import process_alive

    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert process_alive(proc.pid)
        proc.kill()
        deadline = time.monotonic() + 10
        while Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
            assert time.monotonic() < deadline, "the killed child never became a zombie"
            time.sleep(0.01)
        os.kill(proc.pid, 0)  # the zombie answers the plain check
        assert not process_alive(proc.pid)
    finally:
        proc.kill()
        proc.wait()
    assert not process_alive(proc.pid)
