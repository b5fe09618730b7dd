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
POST     /api/sessions/{name}/recording/start        record raw fringe frames
POST     /api/sessions/{name}/recording/stop         stop recording
POST     /api/sessions/{name}/tracking/start         live capture, decode, track (and record)
POST     /api/sessions/{name}/tracking/stop          stop tracking
POST     /api/sessions/{name}/replay                 replay a recording into this session
POST     /api/sessions/{name}/stop                   stop whatever the session runs
GET      /api/sessions/{name}/status                 fps, drops, latency, residuals
GET      /api/sessions/{name}/recording.h5           the raw recording
GET      /api/sessions/{name}/results/{file}         meshes.h5, meshes_obj.zip, meshes_ply.zip,
                                                     parameters.json/.csv, markers.json/.csv
GET      /api/sessions/{name}/events                 Server-Sent Events (live preview, mesh, figures)
GET      /                                           the dashboard (static/)
=======  ==========================================  ====================================

Errors are 4xx with ``{"detail": "..."}`` naming what was wrong (422: the
request's fields, FastAPI's validation format). One run at a time: the rig
has one camera, and a replay takes the machine's cores. With a ``token``,
every request must carry it: ``Authorization: Bearer <token>``, or
``?token=<token>`` (the dashboard's first page load, which sets an HttpOnly
same-site cookie for the page's own requests and its event stream).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import re
import threading
import time
from dataclasses import dataclass
from enum import Enum
from http.cookies import CookieError, SimpleCookie
from pathlib import Path
from typing import Annotated
from urllib.parse import parse_qs

from fastapi import APIRouter, Body, Depends, FastAPI, HTTPException, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles

from rig.service.controller import Controller, ControllerError, Job, JobKind, Run, RunStatus
from rig.service.live import LiveHub, SessionSink
from rig.service.models import (
    SESSION_NAME_PATTERN,
    ErrorBody,
    Health,
    RecordRequest,
    ReplayRequest,
    RunKind,
    RunRecord,
    Session,
    SessionCreate,
    SessionList,
    SessionState,
    Status,
    TrackRequest,
)
from rig.service.results import (
    EXPORTS,
    ResultsError,
    export_zip,
    markers_csv,
    markers_json,
    parameters_csv,
    parameters_json,
    read_results,
)
from rig.service.store import (
    RECORDING_NAME,
    RESULTS_NAME,
    SessionExists,
    SessionNotFound,
    SessionStore,
    StoreError,
)

__all__ = ["create_app", "ServiceState", "ServiceError", "TOKEN_COOKIE"]

STATIC_DIR = Path(__file__).with_name("static")
TOKEN_COOKIE = "facetrack_token"
_TOKEN_RE = re.compile(r"[A-Za-z0-9._~+/=-]{8,512}")
VERSION = "1"


class ServiceError(RuntimeError):
    """The service can't start (data folder, bind address without a token, ...)."""


# ----------------------------------------------------------------------------- state


@dataclass
class ActiveRun:
    session: str
    kind: RunKind
    run: Run
    sink: SessionSink
    started: float
    stop_requested: bool = False


class ServiceState:
    """What the handlers share: the store, the hub, the controller and the run in progress."""

    def __init__(self, store: SessionStore, controller: Controller, hub: LiveHub, poll_s: float = 0.25):
        self.store = store
        self.controller = controller
        self.hub = hub
        self.poll_s = poll_s
        self.active: dict[str, ActiveRun] = {}
        self.run_lock = threading.RLock()

    def status_of(self, name: str) -> Status:
        session = self.store.get(name)
        active = self.active.get(name)
        if active is not None:
            st = active.run.status()
        elif session.runs and session.runs[-1].final_status:
            known = set(RunStatus.__dataclass_fields__)
            st = RunStatus(**{k: v for k, v in session.runs[-1].final_status.items() if k in known})
            st = RunStatus(**{**st.as_dict(), "running": False})
        else:
            st = RunStatus()
        d = st.as_dict()
        if session.state is SessionState.failed or session.state is SessionState.interrupted:
            d["error"] = d.get("error") or session.error
        return Status(session=name, state=session.state, **d)

    def finish(self, active: ActiveRun) -> Session:
        """Record a run that ended (by the monitor, on stop or on shutdown; once per run)."""
        with self.run_lock:
            if self.active.get(active.session) is not active:
                return self.store.get(active.session)
            return self._finish(active)

    def _finish(self, active: ActiveRun) -> Session:
        st = active.run.status()
        if st.error:
            state, outcome = SessionState.failed, "failed"
        else:
            state, outcome = SessionState.completed, "stopped" if active.stop_requested else "completed"
        final = {k: v for k, v in st.as_dict().items() if k != "running"}
        final["running"] = False
        session = self.store.update(active.session, state=state, error=st.error,
                                    end_run={"ended": time.time(), "outcome": outcome, "error": st.error,
                                             "final_status": final})
        session = self.store.refresh_files(active.session)
        self.active.pop(active.session, None)
        self.hub.publish(active.session, "session", session.model_dump(mode="json"))
        self.hub.publish(active.session, "status", self.status_of(active.session).model_dump(mode="json"))
        return session


async def _monitor(state: ServiceState) -> None:
    """Publish the running sessions' figures and close the runs that ended."""
    while True:
        for active in list(state.active.values()):
            try:
                done = active.run.done()
                if done:
                    await asyncio.to_thread(state.finish, active)
                else:
                    st = await asyncio.to_thread(state.status_of, active.session)
                    state.hub.publish(active.session, "status", st.model_dump(mode="json"))
            except (StoreError, OSError, ValueError) as exc:
                state.hub.publish(active.session, "message", {"text": f"service: {exc}", "time": time.time()})
        await asyncio.sleep(state.poll_s)


# ----------------------------------------------------------------------------- auth


class TokenMiddleware:
    """Pure ASGI middleware: every request carries the token (Bearer, ?token=, or the cookie)."""

    def __init__(self, app, token: str):
        self.app = app
        self.token = token.encode()

    def _check(self, candidate: str | None) -> bool:
        return candidate is not None and hmac.compare_digest(candidate.encode(), self.token)

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        auth = headers.get("authorization", "")
        bearer = auth[7:].strip() if auth[:7].lower() == "bearer " else None
        query = parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token", [None])[0]
        cookie = None
        if "cookie" in headers:
            jar = SimpleCookie()
            with contextlib.suppress(CookieError):
                jar.load(headers["cookie"])
            if TOKEN_COOKIE in jar:
                cookie = jar[TOKEN_COOKIE].value
        if self._check(bearer) or self._check(cookie):
            return await self.app(scope, receive, send)
        if self._check(query):
            async def send_with_cookie(message):
                if message["type"] == "http.response.start":
                    value = f"{TOKEN_COOKIE}={query}; HttpOnly; SameSite=Strict; Path=/"
                    message = {**message, "headers": [*message.get("headers", []),
                                                      (b"set-cookie", value.encode("latin-1"))]}
                await send(message)
            return await self.app(scope, receive, send_with_cookie)
        why = "wrong token" if (bearer or query or cookie) else "no token"
        response = JSONResponse({"detail": f"unauthorized: {why}; this service demands its token as "
                                 "'Authorization: Bearer <token>' or '?token=<token>'"}, status_code=401,
                                headers={"WWW-Authenticate": "Bearer"})
        await response(scope, receive, send)


# ----------------------------------------------------------------------------- helpers

_E = {"model": ErrorBody}
ERR_400 = {400: {**_E, "description": "the body is not valid JSON"}}
ERR_401 = {401: {**_E, "description": "the service demands a token and the request carried none or a wrong one"}}
ERR_404 = {404: {**_E, "description": "no such session (or file)"}}
ERR_409 = {409: {**_E, "description": "the request conflicts with the session's state (running, files present, ...)"}}
ERR_507 = {507: {**_E, "description": "the data folder refused the write (unwritable, full)"}}

NameParam = Annotated[str, PathParam(pattern=SESSION_NAME_PATTERN, max_length=64,
                                     description="session name (letters, digits, '.', '_', '-'; no '..')")]


def _get_state(request: Request) -> ServiceState:
    return request.app.state.service


StateDep = Annotated[ServiceState, Depends(_get_state)]


def _http(exc: Exception) -> HTTPException:
    if isinstance(exc, SessionNotFound):
        return HTTPException(404, str(exc))
    if isinstance(exc, SessionExists):
        return HTTPException(409, str(exc))
    if isinstance(exc, StoreError):
        return HTTPException(507, str(exc))
    if isinstance(exc, ValueError):
        return HTTPException(422, str(exc))
    raise exc


def _session(state: ServiceState, name: str) -> Session:
    try:
        return state.store.get(name)
    except (SessionNotFound, ValueError) as exc:
        raise _http(exc) from exc


class ExportName(str, Enum):
    """The downloads made from a session's results."""

    meshes_h5 = "meshes.h5"
    meshes_obj_zip = "meshes_obj.zip"
    meshes_ply_zip = "meshes_ply.zip"
    parameters_json = "parameters.json"
    parameters_csv = "parameters.csv"
    markers_json = "markers.json"
    markers_csv = "markers.csv"


# ----------------------------------------------------------------------------- routers


def _sessions_router() -> APIRouter:
    r = APIRouter(prefix="/api/sessions", tags=["sessions"], responses=ERR_401)

    @r.post("", status_code=201, response_model=Session, responses={**ERR_400, **ERR_409, **ERR_507},
            summary="Create a session")
    def create_session(body: SessionCreate, state: StateDep) -> Session:
        try:
            session = state.store.create(body.name, body.description)
        except (SessionExists, StoreError, ValueError) as exc:
            raise _http(exc) from exc
        state.hub.publish(session.name, "session", session.model_dump(mode="json"))
        return session

    @r.get("", response_model=SessionList, summary="List the sessions, oldest first")
    def list_sessions(state: StateDep) -> SessionList:
        return SessionList(sessions=state.store.list())

    @r.get("/{name}", response_model=Session, responses=ERR_404, summary="One session: state, runs, files")
    def get_session(name: NameParam, state: StateDep) -> Session:
        return _session(state, name)

    return r


def _start(state: ServiceState, name: str, kind: RunKind, *, record: bool, duration_s: float | None = None,
           realtime: bool = False, mode: str = "set", source: str | None = None, overwrite: bool = False) -> Session:
    with state.run_lock:
        session = _session(state, name)
        if state.active:
            other = next(iter(state.active.values()))
            which = "this session" if other.session == name else f"session {other.session!r}"
            raise HTTPException(409, f"the rig is busy: {which} is running a {other.kind.value} run; stop it first")
        folder = state.store.session_dir(name)
        recording_path = folder / RECORDING_NAME if record else None
        results_path = folder / RESULTS_NAME if kind in (RunKind.track, RunKind.replay) else None
        source_path = None
        if kind is RunKind.replay:
            source_name = source or name
            src = session if source_name == name else _session(state, source_name)
            if src.recording is None:
                raise HTTPException(409, f"session {source_name!r}: has no recording to replay")
            if src.recording.n_frames == 0:
                raise HTTPException(409, f"session {source_name!r}: its recording holds no frame")
            source_path = state.store.session_dir(source_name) / RECORDING_NAME
        if recording_path is not None and session.recording is not None:
            raise HTTPException(409, f"session {name!r}: has a recording already ({session.recording.n_frames} "
                                "frames); create a new session to record again")
        if results_path is not None and session.results is not None and not overwrite:
            hint = "; replay with overwrite=true to replace them" if kind is RunKind.replay else \
                "; create a new session, or replay its recording with overwrite=true"
            raise HTTPException(409, f"session {name!r}: has tracked results already{hint}")
        if results_path is not None and overwrite:
            with contextlib.suppress(FileNotFoundError):
                results_path.unlink()
        job = Job(session=name, kind=JobKind(kind.value), session_dir=folder, recording_path=recording_path,
                  results_path=results_path, source_recording=source_path, duration_s=duration_s,
                  realtime=realtime, mode=mode)
        state.hub.forget(name)
        sink = SessionSink(state.hub, name)
        try:
            run = state.controller.start(job, sink)
        except ControllerError as exc:
            raise HTTPException(409, f"session {name!r}: can't start the {kind.value} run: {exc}") from exc
        active_state = {RunKind.record: SessionState.recording, RunKind.track: SessionState.tracking,
                        RunKind.replay: SessionState.replaying}[kind]
        state.active[name] = ActiveRun(name, kind, run, sink, time.time())
        try:
            session = state.store.update(name, state=active_state, error=None,
                                         new_run=RunRecord(kind=kind, started=time.time(),
                                                           source=source if kind is RunKind.replay else None))
        except StoreError as exc:
            run.stop()
            run.wait(10.0)
            state.active.pop(name, None)
            raise _http(exc) from exc
        state.hub.publish(name, "session", session.model_dump(mode="json"))
        return session


def _stop(state: ServiceState, name: str, kind: RunKind | None, wait_s: float = 30.0) -> Session:
    session = _session(state, name)
    active = state.active.get(name)
    if active is None or (kind is not None and active.kind is not kind):
        what = "anything" if kind is None else {RunKind.record: "recording", RunKind.track: "tracking"}[kind]
        raise HTTPException(409, f"session {name!r}: is not {what} (state {session.state.value})")
    active.stop_requested = True
    active.run.stop()
    active.run.wait(wait_s)
    if not active.run.done():
        return state.store.get(name)  # still closing its files; the monitor records the end
    return state.finish(active)


def _control_router() -> APIRouter:
    r = APIRouter(prefix="/api/sessions/{name}", tags=["control"], responses={**ERR_401, **ERR_404, **ERR_409})

    @r.post("/recording/start", response_model=Session, responses={**ERR_400, **ERR_507},
            summary="Record raw fringe frames from the rig into the session's recording.h5")
    def start_recording(name: NameParam, state: StateDep,
                        body: Annotated[RecordRequest | None, Body()] = None) -> Session:
        body = body or RecordRequest()
        return _start(state, name, RunKind.record, record=True, duration_s=body.duration_s)

    @r.post("/recording/stop", response_model=Session, summary="Stop recording (the file is closed when it returns)")
    def stop_recording(name: NameParam, state: StateDep) -> Session:
        return _stop(state, name, RunKind.record)

    @r.post("/tracking/start", response_model=Session, responses={**ERR_400, **ERR_507},
            summary="Live capture, decode and tracking (and recording, unless record=false)")
    def start_tracking(name: NameParam, state: StateDep,
                       body: Annotated[TrackRequest | None, Body()] = None) -> Session:
        body = body or TrackRequest()
        return _start(state, name, RunKind.track, record=body.record, duration_s=body.duration_s, mode=body.mode)

    @r.post("/tracking/stop", response_model=Session, summary="Stop live tracking")
    def stop_tracking(name: NameParam, state: StateDep) -> Session:
        return _stop(state, name, RunKind.track)

    @r.post("/replay", response_model=Session, responses={**ERR_400, **ERR_507},
            summary="Replay a recording (this session's or another's) through decode, stream and track")
    def replay(name: NameParam, state: StateDep, body: Annotated[ReplayRequest | None, Body()] = None) -> Session:
        body = body or ReplayRequest()
        return _start(state, name, RunKind.replay, record=False, realtime=body.realtime, mode=body.mode,
                      source=body.source, overwrite=body.overwrite)

    @r.post("/stop", response_model=Session, summary="Stop whatever the session runs")
    def stop(name: NameParam, state: StateDep) -> Session:
        return _stop(state, name, None)

    @r.get("/status", response_model=Status,
           summary="Frame rate, drops, latency and tracker residuals of the session's run")
    def status(name: NameParam, state: StateDep) -> Status:
        _session(state, name)
        return state.status_of(name)

    return r


def _files_router() -> APIRouter:
    r = APIRouter(prefix="/api/sessions/{name}", tags=["results"], responses={**ERR_401, **ERR_404, **ERR_409})

    @r.get("/recording.h5", response_class=FileResponse, summary="The raw fringe recording (HDF5)",
           responses={200: {"content": {"application/x-hdf5": {"schema": {"type": "string", "format": "binary"}}},
                            "description": "the recording"}})
    def recording(name: NameParam, state: StateDep):
        session = _session(state, name)
        if session.recording is None:
            raise HTTPException(404, f"session {name!r}: has no recording")
        if name in state.active and state.active[name].kind is not RunKind.replay:
            raise HTTPException(409, f"session {name!r}: is still recording; download it when the run ended")
        return FileResponse(state.store.file_path(name, RECORDING_NAME), media_type="application/x-hdf5",
                            filename=f"{name}_recording.h5")

    content = {media: {"schema": {"type": "string", "format": "binary"} if media not in ("application/json",)
                       else {"type": "object"}} for media in sorted({m for m, _ in EXPORTS.values()})}

    @r.get("/results/{file}", summary="Download the tracked results",
           description="\n".join(f"* `{k}`: {d}" for k, (_, d) in EXPORTS.items()),
           responses={200: {"content": content, "description": "the file"}}, response_class=Response)
    def results(name: NameParam, file: ExportName, state: StateDep):
        session = _session(state, name)
        if session.results is None:
            raise HTTPException(404, f"session {name!r}: has no tracked results (track live or replay a recording)")
        if name in state.active:
            raise HTTPException(409, f"session {name!r}: is {session.state.value}; its results are ready when the "
                                "run ended")
        path = state.store.file_path(name, RESULTS_NAME)
        media = EXPORTS[file.value][0]
        if file is ExportName.meshes_h5:
            return FileResponse(path, media_type=media, filename=f"{name}_meshes.h5")
        try:
            if file in (ExportName.meshes_obj_zip, ExportName.meshes_ply_zip):
                out = state.store.file_path(name, f"exports/{file.value}")
                if not out.is_file() or out.stat().st_mtime < path.stat().st_mtime:
                    try:
                        export_zip(read_results(path), "obj" if "obj" in file.value else "ply", out)
                    except OSError as exc:
                        raise HTTPException(507, f"session {name!r}: can't write {file.value}: "
                                            f"{exc.strerror or exc}") from exc
                return FileResponse(out, media_type=media, filename=f"{name}_{file.value}")
            res = read_results(path)
            if file is ExportName.parameters_json:
                return JSONResponse(parameters_json(res))
            if file is ExportName.markers_json:
                return JSONResponse(markers_json(res))
            text = parameters_csv(res) if file is ExportName.parameters_csv else markers_csv(res)
            return Response(text, media_type="text/csv",
                            headers={"Content-Disposition": f'attachment; filename="{name}_{file.value}"'})
        except ResultsError as exc:
            raise HTTPException(404 if "no tracked markers" in str(exc) else 409, str(exc)) from exc

    return r


def _events_router() -> APIRouter:
    r = APIRouter(prefix="/api/sessions/{name}", tags=["live"], responses={**ERR_401, **ERR_404})

    @r.get("/events", response_class=StreamingResponse, summary="Live updates (Server-Sent Events)",
           description="A text/event-stream of the session's events: `session`, `status`, `preview`, `cloud`, "
                       "`topology`, `mesh`, `message` (their JSON is described in rig.service.live). The latest "
                       "event of each kind comes first; a comment line every few seconds keeps it open.",
           responses={200: {"content": {"text/event-stream": {"schema": {"type": "string"}}},
                            "description": "the event stream"}})
    async def events(name: NameParam, request: Request, state: StateDep):
        session = await asyncio.to_thread(_session, state, name)
        hub = state.hub
        sub = hub.subscribe(name)
        hub.publish(name, "session", session.model_dump(mode="json"))

        async def stream():
            try:
                yield b"retry: 2000\n\n"
                while not hub.closed:
                    try:
                        event = await asyncio.wait_for(sub.queue.get(), timeout=5.0)
                    except asyncio.TimeoutError:
                        if await request.is_disconnected():
                            break
                        yield b": keep-alive\n\n"
                        continue
                    if event is None:
                        break
                    yield event.encode()
            finally:
                hub.unsubscribe(sub)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    return r


# ----------------------------------------------------------------------------- app


def create_app(data_dir: str | Path, token: str | None = None, controller: Controller | None = None,
               poll_s: float = 0.25) -> FastAPI:
    """The service's FastAPI app.

    Parameters
    ----------
    data_dir : the data folder (see :mod:`rig.service.store`); checked now: ServiceError says
        why when it can't be created, written or is in use by another service
    token : when given, every request must carry it (see the module docstring)
    controller : what drives the rig (default: :func:`rig.service.pipeline_controller.default_controller`)
    poll_s : s, how often the running session's figures are published and its end checked
    """
    if token is not None and (not isinstance(token, str) or not _TOKEN_RE.fullmatch(token)):
        raise ServiceError("token: expected at least 8 characters of letters, digits and . _ ~ + / = -, got "
                           f"{len(token) if isinstance(token, str) else type(token).__name__} characters")
    store = SessionStore(data_dir)
    try:
        store.open()
    except StoreError as exc:
        raise ServiceError(str(exc)) from exc
    if controller is None:
        from rig.service.pipeline_controller import default_controller

        controller = default_controller()
    hub = LiveHub()
    state = ServiceState(store, controller, hub, poll_s=poll_s)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        hub.attach(asyncio.get_running_loop())
        task = asyncio.create_task(_monitor(state))
        try:
            yield
        finally:
            hub.close()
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
            await asyncio.to_thread(controller.close)
            store.close()

    app = FastAPI(title="facetrack rig service", version=VERSION, lifespan=lifespan,
                  description=__doc__.split("\n\n")[0] + ". Sessions, recording, live tracking, replay, "
                  "status, results and live updates of the structured-light rig.")
    app.state.service = state
    if token is not None:
        app.add_middleware(TokenMiddleware, token=token)

    @app.get("/api/health", response_model=Health, tags=["service"], responses=ERR_401, summary="The service is up")
    def health() -> Health:
        return Health(ok=True, version=VERSION, controller=getattr(controller, "description", type(controller).__name__),
                      token_required=token is not None)

    app.include_router(_sessions_router())
    app.include_router(_control_router())
    app.include_router(_files_router())
    app.include_router(_events_router())

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def dashboard() -> HTMLResponse:
        return HTMLResponse((STATIC_DIR / "index.html").read_text(encoding="utf-8"),
                            headers={"Cache-Control": "no-store"})

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
