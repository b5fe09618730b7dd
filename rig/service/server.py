"""Running the service under uvicorn: the bind rule and a server that ends its event streams.

:func:`check_bind` is the rule: 127.0.0.1 (any loopback address, or
``localhost``) by default; any other address demands a token. Server-Sent
Event streams never end by themselves, so :class:`ServiceServer` closes the
app's :class:`~rig.service.live.LiveHub` when uvicorn begins to shut down,
before it waits for the open connections.
"""

from __future__ import annotations

import ipaddress
import socket

import uvicorn

from rig.service.errors import ServiceError

__all__ = ["is_loopback", "check_bind", "ServiceServer", "make_server"]


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def check_bind(host: str, token: str | None) -> None:
    """Raise ServiceError unless binding to ``host`` with ``token`` is allowed."""
    if not host:
        raise ServiceError("host: expected an address to bind to, got an empty string")
    if not is_loopback(host) and not token:
        raise ServiceError(f"host: {host} is not a loopback address, so the service demands a token: give --token "
                           "or set FACETRACK_TOKEN (or bind to 127.0.0.1)")


class ServiceServer(uvicorn.Server):
    """uvicorn's server, ending the app's event streams as it begins to shut down."""

    def __init__(self, config: uvicorn.Config, hub=None):
        super().__init__(config)
        self.hub = hub

    async def shutdown(self, sockets=None):
        if self.hub is not None:
            self.hub.close()
        await super().shutdown(sockets=sockets)


def make_server(app, host: str = "127.0.0.1", port: int = 8000, log_level: str = "info") -> tuple[ServiceServer, socket.socket]:
    """A server for ``app`` and its bound listening socket (``port`` 0: a free port; see ``getsockname()``).

    Run it with ``server.run(sockets=[sock])`` (blocking) or in a thread.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host.strip("[]"), port))
    except OSError as exc:
        sock.close()
        raise ServiceError(f"--host {host} --port {port}: can't bind: {exc.strerror or exc}") from exc
    sock.listen(128)
    sock.set_inheritable(True)
    config = uvicorn.Config(app, log_level=log_level, lifespan="on", timeout_graceful_shutdown=5,
                            access_log=log_level == "debug", ws="none")
    hub = getattr(getattr(getattr(app, "state", None), "service", None), "hub", None)
    return ServiceServer(config, hub=hub), sock
