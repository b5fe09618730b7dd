"""The FastAPI service: sessions, runs, status, results, live events and the dashboard.

``create_app(data_dir, token=None, controller=None)`` builds the app; the
``rig serve`` command (:mod:`rig.cli.serve`) runs it under uvicorn. The
endpoints (all documented in ``/openapi.json``, browsable at ``/docs``):

=======  ==========================================  ====================================
method   path                                        what
=======  ==========================================  ====================================
GET      /api/health                                 service up, controller, token needed
POST     /api/sessions                               create a session
GET      /api/sessions                               list sessions
GET      /api/sessions/{name}                        one session, its runs and files
PUT      /api/sessions/{name}/landmarks              the first frame's landmarks (before the first run)
GET      /api/sessions/{name}/landmarks              the session's stored landmarks
POST     /api/sessions/{name}/recording/start        record raw fringe frames
POST     /api/sessions/{name}/recording/stop         stop recording
POST     /api/sessions/{name}/tracking/start         live capture, decode, track (and record)
POST     /api/sessions/{name}/tracking/stop          stop tracking
POST     /api/sessions/{name}/replay                 replay a recording into this session
POST     /api/sessions/{name}/batch                  re-track sessions' recordings as one batch (Dask)
POST     /api/sessions/{name}/stop                   stop whatever the session runs
GET      /api/sessions/{name}/status                 fps, drops, latency, residuals
GET      /api/sessions/{name}/recording.h5           the raw recording
GET      /api/sessions/{name}/results/{file}         meshes.h5, meshes_obj.zip, meshes_ply.zip,
                                                     parameters.json/.csv, markers.json/.csv
GET      /api/sessions/{name}/events                 Server-Sent Events (live preview, mesh, figures)
GET      /                                           the dashboard (static/)
=======  ==========================================  ====================================

Errors are 4xx with ``{"detail": "..."}`` naming what was wrong (422: the
request's fields, FastAPI's validation format without the values that came;
413: a body over ``max_body_bytes``). One run at a time: the rig
has one camera, and a replay takes the machine's cores. With a ``token``,
every request must carry it: ``Authorization: Bearer <token>``, or the HttpOnly
same-site cookie set by the dashboard's first page load, ``/?token=<token>``
(the one URL that may carry it: answered with a redirect to ``/`` without it).

The app is laid out as FastAPI's examples lay one out: one router per resource
(:mod:`rig.service.routers`: sessions, landmarks, control, batch, files, events), the handlers'
dependencies in :mod:`rig.service.deps`, the errors and their HTTP answers in
:mod:`rig.service.errors`, the token in :mod:`rig.service.auth`, the shared state
in :mod:`rig.service.state` and the settings in :mod:`rig.service.settings`; this
module makes the app and its lifespan.
"""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from rig.service import routers
from rig.service.auth import TokenMiddleware
from rig.service.controller import Controller
from rig.service.errors import ERR_401, ServiceError
from rig.service.limits import DEFAULT_MAX_BODY_BYTES, BodyLimitMiddleware, validation_error_handler
from rig.service.live import LiveHub
from rig.service.models import Health
from rig.service.settings import ServiceSettings
from rig.service.state import ServiceState, monitor
from rig.service.store import SessionStore, StoreError

__all__ = ["create_app", "ServiceError"]

STATIC_DIR = Path(__file__).with_name("static")
VERSION = "1"


def _lifespan(state: ServiceState):
    """The app's lifespan: the live hub and the monitor run while it serves; at the end every run is
    stopped and recorded, the controller frees the devices and the store closes."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        state.hub.attach(asyncio.get_running_loop())
        task = asyncio.create_task(monitor(state))
        try:
            yield
        finally:
            state.hub.close()
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            for active in list(state.active.values()):
                active.stop_requested = True
                active.run.stop()
            for active in list(state.active.values()):
                await asyncio.to_thread(active.run.wait, 30.0)
                with contextlib.suppress(StoreError, OSError):
                    await asyncio.to_thread(state.finish, active)
            await asyncio.to_thread(state.controller.close)
            state.store.close()

    return lifespan


def create_app(data_dir: str | Path, token: str | None = None, controller: Controller | None = None,
               poll_s: float = 0.25, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES) -> FastAPI:
    """The service's FastAPI app.

    Parameters
    ----------
    data_dir : the data folder (see :mod:`rig.service.store`); checked now: ServiceError says
        why when it can't be created, written or is in use by another service
    token : when given, every request must carry it (see the module docstring)
    controller : what drives the rig (default: :func:`rig.service.pipeline_controller.default_controller`)
    poll_s : s, how often the running session's figures are published and its end checked
    max_body_bytes : the largest request body taken (a larger one gets 413)
    """
    settings = ServiceSettings.checked(data_dir=data_dir, token=token, poll_s=poll_s, max_body_bytes=max_body_bytes)
    store = SessionStore(settings.data_dir)
    try:
        store.open()
    except StoreError as exc:
        raise ServiceError(str(exc)) from exc
    if controller is None:
        from rig.service.pipeline_controller import default_controller  # the pipeline: heavy, tests inject a fake

        controller = default_controller()
    state = ServiceState(store, controller, LiveHub(), poll_s=settings.poll_s)

    app = FastAPI(title="facetrack rig service", version=VERSION, lifespan=_lifespan(state),
                  description=__doc__.split("\n\n")[0] + ". Sessions, recording, live tracking, replay, "
                  "status, results and live updates of the structured-light rig.")
    app.state.service = state
    app.state.settings = settings
    app.add_exception_handler(RequestValidationError, validation_error_handler)
    if settings.token is not None:
        app.add_middleware(TokenMiddleware, token=settings.token)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)  # outermost: before the token

    @app.get("/api/health", response_model=Health, tags=["service"], responses=ERR_401, summary="The service is up")
    def health() -> Health:
        return Health(ok=True, version=VERSION, controller=getattr(controller, "description", type(controller).__name__),
                      token_required=settings.token is not None)

    for router in (routers.sessions, routers.landmarks, routers.control, routers.batch, routers.files,
                   routers.events):
        app.include_router(router)

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def dashboard() -> HTMLResponse:
        return HTMLResponse((STATIC_DIR / "index.html").read_text(encoding="utf-8"),
                            headers={"Cache-Control": "no-store"})

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
