"""``rig serve``: the REST service and the dashboard, under uvicorn.

It binds 127.0.0.1:8000 by default; any other address demands a token
(``--token`` or the environment variable ``FACETRACK_TOKEN``), which every
request must then carry. The dashboard is at ``http://HOST:PORT/`` (with
``?token=...`` when a token is set), the API's documentation at ``/docs``.
The flags over the environment make the service's settings
(:class:`rig.service.settings.ServiceSettings`).
"""

from __future__ import annotations

import argparse
import sys

from rig.service.settings import DEFAULT_DATA_DIR, LogLevel, ServiceSettings

__all__ = ["add_parser", "cmd_serve", "settings_of"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``serve`` to the ``rig`` command's subparsers; returns its parser."""
    p = subparsers.add_parser("serve", help="run the REST service and the web dashboard (uvicorn)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; any other address "
                   "demands a token)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000; 0: any free port)")
    p.add_argument("--data-dir", default=None,
                   help=f"folder of the sessions and the index (default $FACETRACK_DATA_DIR or {DEFAULT_DATA_DIR})")
    p.add_argument("--token", default=None, help="token every request must carry (default $FACETRACK_TOKEN); "
                   "required off loopback")
    p.add_argument("--rig-config", "--config", dest="rig_config", default=None, help="rig configuration (YAML, "
                   "deploy/rig.example.yaml) of the hardware; default: the simulated rig with a synthetic smiling "
                   "subject (--config: the same, as deploy/systemd/facetrack-rig.service spells it)")
    p.add_argument("--landmarks", default=None, help="first frame's landmarks (JSON: iBUG number -> [x, y, z] mm) for "
                   "tracking from the rig of --rig-config; without them the rig records (with its preview) but "
                   "doesn't track")
    p.add_argument("--clock", default="realtime", choices=["realtime", "simulated"],
                   help="simulated rig: 'realtime' paces it like the real one (120 camera frames/s); 'simulated' "
                   "runs as fast as rendering goes (default realtime)")
    p.add_argument("--log-level", default="info", choices=[level.value for level in LogLevel])
    p.set_defaults(func=cmd_serve)
    return p


def settings_of(args, environ=None) -> ServiceSettings:
    """The service's settings from ``rig serve``'s flags over the environment
    (:data:`rig.service.settings.ENVIRONMENT`).

    Raises ServiceError naming the flag.
    """
    flags = {name: getattr(args, name) for name in ServiceSettings.model_fields if hasattr(args, name)}
    return ServiceSettings.from_env(environ, **flags)


def cmd_serve(args) -> int:
    """Run the service until interrupted; 2 with a one-line message when it can't start."""
    from rig.service.app import create_app
    from rig.service.errors import ServiceError
    from rig.service.pipeline_controller import default_controller
    from rig.service.server import check_bind, make_server

    try:
        settings = settings_of(args)
        check_bind(settings.host, settings.token)
        controller = default_controller(rig_config=settings.rig_config, clock=settings.clock,
                                        landmarks=settings.landmarks)
        app = create_app(settings.data_dir, token=settings.token, controller=controller, poll_s=settings.poll_s)
        server, sock = make_server(app, settings.host, settings.port, log_level=settings.log_level.value)
    except ServiceError as exc:
        print(f"rig serve: {exc}", file=sys.stderr)
        return 2
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    query = "?token=<token>" if settings.token else ""
    print(f"rig serve: data in {settings.data_dir}; dashboard http://{shown}:{port}/{query}, "
          f"API documentation http://{shown}:{port}/docs", flush=True)
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
    return 0
