"""``/api/sessions/{name}/...``: start and stop a session's runs (record, track, replay), and its status.

One run at a time: the rig has one camera, and a replay takes the machine's cores.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Annotated

from fastapi import APIRouter, Body, HTTPException, Response
from fastapi.exceptions import RequestValidationError

from rig.service.controller import ControllerError, Job, JobKind, RecordingUnreadable
from rig.service.deps import NameParam, SessionDep, StateDep, session_or_404
from rig.service.errors import ERR_400, ERR_401, ERR_404, ERR_409, ERR_413, ERR_507, http_error
from rig.service.live import SessionSink
from rig.service.models import (Landmarks, RecordRequest, ReplayRequest, RunKind, RunRecord, Session, SessionState,
                                Status, TrackRequest)
from rig.service.state import ActiveRun, ServiceState
from rig.service.store import RECORDING_NAME, RESULTS_NAME, StoreError

__all__ = ["router"]

router = APIRouter(prefix="/api/sessions/{name}", tags=["control"], responses={**ERR_401, **ERR_404, **ERR_409})

_ACTIVE_STATE = {RunKind.record: SessionState.recording, RunKind.track: SessionState.tracking,
                 RunKind.replay: SessionState.replaying}


def _replay_source(state: ServiceState, session: Session, source: str | None):
    """The recording a replay into ``session`` plays: its own, or session ``source``'s.

    409 when it has none; 422 (FastAPI's validation format, at ``source`` or at the path's ``name``)
    naming the file and the reason when the controller can't play it: refused now, before anything is
    started or any file touched, rather than failing later in the background.
    """
    source_name = source or session.name
    src = session if source_name == session.name else session_or_404(state, source_name)
    if src.recording is None:
        raise HTTPException(409, f"session {source_name!r}: has no recording to replay")
    if src.recording.n_frames == 0:
        raise HTTPException(409, f"session {source_name!r}: its recording holds no frame")
    path = state.store.session_dir(source_name) / RECORDING_NAME
    try:
        state.controller.check_recording(path)
    except RecordingUnreadable as exc:
        where = ["body", "source"] if source else ["path", "name"]
        raise RequestValidationError([{"loc": where, "type": "recording_unreadable",
                                       "msg": f"session {source_name!r}: its {RECORDING_NAME} can't be "
                                              f"replayed: {exc}"}]) from exc
    return path


def _given_landmarks(state: ServiceState, name: str) -> Landmarks | None:
    """The landmarks stored for session ``name`` (PUT .../landmarks), for its tracking or replay run; 409 when
    its landmarks.json can't be read (rather than tracking from other landmarks than those given)."""
    try:
        return state.store.landmarks(name)
    except StoreError as exc:
        raise http_error(exc) from exc


def _job(state: ServiceState, session: Session, kind: RunKind, *, record: bool, duration_s: float | None,
         realtime: bool, mode: str, source: str | None, overwrite: bool) -> Job:
    """The controller's job for a new run of ``session``; 409 when the session's files are in the way."""
    name = session.name
    folder = state.store.session_dir(name)
    recording_path = folder / RECORDING_NAME if record else None
    results_path = folder / RESULTS_NAME if kind in (RunKind.track, RunKind.replay) else None
    source_path = _replay_source(state, session, source) if kind is RunKind.replay else None
    if recording_path is not None and session.recording is not None:
        raise HTTPException(409, f"session {name!r}: has a recording already ({session.recording.n_frames} "
                            "frames); create a new session to record again")
    # results that hold no frame (a run that failed before its first) are in nobody's way
    has_results = session.results is not None and session.results.n_frames != 0
    if results_path is not None and has_results and not overwrite:
        hint = "; replay with overwrite=true to replace them" if kind is RunKind.replay else \
            "; create a new session, or replay its recording with overwrite=true"
        raise HTTPException(409, f"session {name!r}: has tracked results already{hint}")
    given = _given_landmarks(state, name) if results_path is not None else None
    if results_path is not None and overwrite:
        with contextlib.suppress(FileNotFoundError):
            results_path.unlink()
    return Job(session=name, kind=JobKind(kind.value), session_dir=folder, recording_path=recording_path,
               results_path=results_path, source_recording=source_path, duration_s=duration_s,
               realtime=realtime, mode=mode, landmarks=None if given is None else
               {int(k): list(xyz) for k, xyz in given.landmarks.items()},
               landmark_sigma_mm=None if given is None else given.sigma_mm)


def _start(state: ServiceState, name: str, kind: RunKind, *, record: bool, duration_s: float | None = None,
           realtime: bool = False, mode: str = "set", source: str | None = None, overwrite: bool = False) -> Session:
    with state.run_lock:
        session = session_or_404(state, name)
        if state.active:
            other = next(iter(state.active.values()))
            which = "this session" if other.session == name else f"session {other.session!r}"
            raise HTTPException(409, f"the rig is busy: {which} is running a {other.kind.value} run; stop it first")
        job = _job(state, session, kind, record=record, duration_s=duration_s, realtime=realtime, mode=mode,
                   source=source, overwrite=overwrite)
        state.hub.forget(name)
        sink = SessionSink(state.hub, name)
        try:
            run = state.controller.start(job, sink)
        except ControllerError as exc:
            raise HTTPException(409, f"session {name!r}: can't start the {kind.value} run: {exc}") from exc
        state.active[name] = ActiveRun(name, kind, run, sink, time.time())
        try:
            session = state.store.update(name, state=_ACTIVE_STATE[kind], error=None,
                                         new_run=RunRecord(kind=kind, started=time.time(),
                                                           source=source if kind is RunKind.replay else None))
        except StoreError as exc:
            run.stop()
            run.wait(10.0)
            state.active.pop(name, None)
            raise http_error(exc) from exc
        state.hub.publish(name, "session", session.model_dump(mode="json"))
        return session


#: s a stop waits for the run to end before it answers 202 (the run then ends in the background)
STOP_WAIT_S = 0.5

_STOP_RESPONSES = {
    200: {"description": "the run ended (its files are closed): the session, completed or failed"},
    202: {"model": Session, "description": "the run was asked to stop and is finishing in the background: "
          "the session, state `stopping` (then `completed` or `failed`, in its events and its record)"}}


async def _stop(state: ServiceState, session: Session, kind: RunKind | None, response: Response) -> Session:
    """Ask the session's run to stop; its end if it comes within :data:`STOP_WAIT_S`, else 202 ``stopping``.

    Never waits longer (a live run drains what it captured, which takes seconds) and holds no worker
    thread while it waits, so any number of stops leave the service answering.
    """
    name = session.name
    active = state.active.get(name)
    if active is None or (kind is not None and active.kind is not kind):
        what = "anything" if kind is None else {RunKind.record: "recording", RunKind.track: "tracking"}[kind]
        raise HTTPException(409, f"session {name!r}: is not {what} (state {session.state.value})")
    active.stop_requested = True
    active.run.stop()  # returns at once (the Run contract)
    deadline = time.monotonic() + STOP_WAIT_S
    while not active.run.done() and time.monotonic() < deadline:
        await asyncio.sleep(0.02)
    try:
        if active.run.done():
            return await asyncio.to_thread(state.finish, active)
        response.status_code = 202
        return await asyncio.to_thread(state.mark_stopping, active)
    except StoreError as exc:
        raise http_error(exc) from exc


@router.post("/recording/start", response_model=Session, responses={**ERR_400, **ERR_413, **ERR_507},
             summary="Record raw fringe frames from the rig into the session's recording.h5")
def start_recording(name: NameParam, state: StateDep,
                    body: Annotated[RecordRequest | None, Body()] = None) -> Session:
    body = body or RecordRequest()
    return _start(state, name, RunKind.record, record=True, duration_s=body.duration_s)


@router.post("/recording/stop", response_model=Session, responses=_STOP_RESPONSES,
             summary="Stop recording (200: the file is closed; 202: it is being closed)")
async def stop_recording(session: SessionDep, state: StateDep, response: Response) -> Session:
    return await _stop(state, session, RunKind.record, response)


@router.post("/tracking/start", response_model=Session, responses={**ERR_400, **ERR_413, **ERR_507},
             summary="Live capture, decode and tracking (and recording, unless record=false)")
def start_tracking(name: NameParam, state: StateDep,
                   body: Annotated[TrackRequest | None, Body()] = None) -> Session:
    body = body or TrackRequest()
    return _start(state, name, RunKind.track, record=body.record, duration_s=body.duration_s, mode=body.mode)


@router.post("/tracking/stop", response_model=Session, responses=_STOP_RESPONSES, summary="Stop live tracking")
async def stop_tracking(session: SessionDep, state: StateDep, response: Response) -> Session:
    return await _stop(state, session, RunKind.track, response)


@router.post("/replay", response_model=Session, responses={**ERR_400, **ERR_413, **ERR_507},
             summary="Replay a recording (this session's or another's) through decode, stream and track")
def replay(name: NameParam, state: StateDep, body: Annotated[ReplayRequest | None, Body()] = None) -> Session:
    body = body or ReplayRequest()
    return _start(state, name, RunKind.replay, record=False, realtime=body.realtime, mode=body.mode,
                  source=body.source, overwrite=body.overwrite)


@router.post("/stop", response_model=Session, responses=_STOP_RESPONSES, summary="Stop whatever the session runs")
async def stop(session: SessionDep, state: StateDep, response: Response) -> Session:
    return await _stop(state, session, None, response)


@router.get("/status", response_model=Status,
            summary="Frame rate, drops, latency and tracker residuals of the session's run")
def status(session: SessionDep, state: StateDep) -> Status:
    return state.status_of(session.name)
