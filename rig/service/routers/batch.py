"""``/api/sessions/{name}/batch``: re-track a set of sessions' recordings as one batch (:mod:`rig.batch`, on Dask).

The session named in the path runs the batch (its state is ``batch``, its status carries the batch's
progress: ``batch_recordings``, ``batch_done``, ``batch_skipped``, ``batch_failed``, ``tracked`` and
``fps``); each session of the body gets its recording re-tracked into its own ``results.h5`` (replaced
only once complete, so a download meanwhile gets the old file whole). The summary files go to the
running session's ``batch/`` folder. One run at a time, as for every run: the batch takes the machine's cores.
"""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Body, HTTPException

from rig.service.controller import ControllerError, Job, JobKind
from rig.service.deps import NameParam, StateDep, session_or_404
from rig.service.errors import ERR_400, ERR_401, ERR_404, ERR_409, ERR_507, http_error
from rig.service.live import SessionSink
from rig.service.models import BatchRequest, RunKind, RunRecord, Session, SessionState
from rig.service.state import ActiveRun, ServiceState
from rig.service.store import RECORDING_NAME, RESULTS_NAME, StoreError

__all__ = ["router"]

router = APIRouter(prefix="/api/sessions/{name}", tags=["control"], responses={**ERR_401, **ERR_404, **ERR_409})


def _pairs(state: ServiceState, sessions: list[str]) -> tuple:
    """(recording, results) of each session; 404 for a session that doesn't exist, 409 for one without frames."""
    pairs = []
    for source in sessions:
        session = session_or_404(state, source)
        if session.recording is None or not session.recording.n_frames:
            raise HTTPException(409, f"session {source!r}: has no recording to re-track")
        folder = state.store.session_dir(source)
        pairs.append((folder / RECORDING_NAME, folder / RESULTS_NAME))
    return tuple(pairs)


@router.post("/batch", response_model=Session, responses={**ERR_400, **ERR_507},
             summary="Re-track a set of sessions' recordings as one batch (Dask), each into its results")
def start_batch(name: NameParam, state: StateDep, body: Annotated[BatchRequest | None, Body()] = None) -> Session:
    body = body or BatchRequest()
    sessions = body.sessions or [name]
    with state.run_lock:
        session_or_404(state, name)
        if state.active:
            other = next(iter(state.active.values()))
            which = "this session" if other.session == name else f"session {other.session!r}"
            raise HTTPException(409, f"the rig is busy: {which} is running a {other.kind.value} run; stop it first")
        folder = state.store.session_dir(name)
        job = Job(session=name, kind=JobKind.batch, session_dir=folder, batch=_pairs(state, sessions),
                  workers=body.workers, overwrite=body.overwrite)
        state.hub.forget(name)
        sink = SessionSink(state.hub, name)
        try:
            run = state.controller.start(job, sink)
        except ControllerError as exc:
            raise HTTPException(409, f"session {name!r}: can't start the batch: {exc}") from exc
        state.active[name] = ActiveRun(name, RunKind.batch, run, sink, time.time(), writes=tuple(sessions))
        try:
            session = state.store.update(name, state=SessionState.batch, error=None,
                                         new_run=RunRecord(kind=RunKind.batch, started=time.time(), sessions=sessions))
        except StoreError as exc:
            run.stop()
            run.wait(10.0)
            state.active.pop(name, None)
            raise http_error(exc) from exc
        state.hub.publish(name, "session", session.model_dump(mode="json"))
        return session
