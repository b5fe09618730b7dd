"""A real uvicorn server on 127.0.0.1 (a free port) in a thread, for the service tests."""

from __future__ import annotations

import threading
import time

import httpx
import pytest

from rig.service.app import create_app
from rig.service.server import make_server
from tests.rig.service.fakes import FakeController


class LiveServer:
    """The service running under uvicorn in a thread; ``url`` is its base address."""

    def __init__(self, data_dir, controller=None, token=None):
        self.controller = controller if controller is not None else FakeController()
        self.app = create_app(data_dir, token=token, controller=self.controller, poll_s=0.05)
        self.server, self.sock = make_server(self.app, "127.0.0.1", 0, log_level="warning")
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> "LiveServer":
        self.thread.start()
        deadline = time.monotonic() + 10
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("the test server did not start")
            time.sleep(0.01)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(15)
        self.sock.close()
        if self.thread.is_alive():
            raise RuntimeError("the test server did not stop within 15 s")


@pytest.fixture
def live(tmp_path):
    with LiveServer(tmp_path / "data") as server:
        yield server


@pytest.fixture
def client(live):
    with httpx.Client(base_url=live.url, timeout=10) as c:
        yield c


def wait_for(predicate, timeout_s: float = 10.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def recorded_session(client, name: str) -> dict:
    """Create session ``name``, record at least 3 frames and stop; the session once its recording ended."""
    client.post("/api/sessions", json={"name": name})
    client.post(f"/api/sessions/{name}/recording/start", json={})
    wait_for(lambda: client.get(f"/api/sessions/{name}/status").json()["recorded_frames"] >= 3, what="3 frames")
    return wait_for(lambda: client.post(f"/api/sessions/{name}/stop").status_code == 200
                    and client.get(f"/api/sessions/{name}").json(), what="the recording's end")
