"""Run the service with the fake controller in its own process (for the restart tests).

``python -m tests.rig.service.serve_fake DATA_DIR PORT_FILE [--pipeline]``: serves on 127.0.0.1, a free
port, which it writes to PORT_FILE once it listens; with ``--pipeline``, the real pipeline on the simulated
rig (its simulated clock) instead of the fake controller.
"""

from __future__ import annotations

import sys
from pathlib import Path

from rig.service.app import create_app
from rig.service.server import make_server
from tests.rig.service.fakes import FakeController


def main(argv: list[str]) -> int:
    data_dir, port_file = Path(argv[0]), Path(argv[1])
    if "--pipeline" in argv[2:]:
        from rig.service.pipeline_controller import PipelineController

        controller = PipelineController(clock="simulated")
    else:
        controller = FakeController(rate_hz=20)
    app = create_app(data_dir, controller=controller, poll_s=0.05)
    server, sock = make_server(app, "127.0.0.1", 0, log_level="warning")
    tmp = port_file.with_suffix(".tmp")
    tmp.write_text(str(sock.getsockname()[1]))
    tmp.replace(port_file)
    server.run(sockets=[sock])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
