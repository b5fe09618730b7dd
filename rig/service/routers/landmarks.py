"""``/api/sessions/{name}/landmarks``: the first frame's landmarks a session's tracking or replay run starts from.

They are given before the session's first run (state ``created``): a PUT while a run is going on, or
after one, is refused with 409 and changes nothing (the running capture is never touched; a finished
session's results were tracked from other landmarks). The session's next tracking or replay run takes
them (:class:`rig.service.controller.Job` ``landmarks``), in place of ``rig serve --landmarks`` and of
the face the tracker would find itself.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from rig.service.deps import NameParam, SessionDep, StateDep, session_or_404
from rig.service.errors import ERR_400, ERR_401, ERR_404, ERR_409, ERR_413, ERR_507, http_error
from rig.service.models import ACTIVE_STATES, Landmarks, LandmarksPut, Session, SessionState
from rig.service.state import ServiceState
from rig.service.store import StoreError

__all__ = ["router"]

router = APIRouter(prefix="/api/sessions/{name}", tags=["sessions"], responses={**ERR_401, **ERR_404})


def _why_not(state: ServiceState, session: Session) -> str | None:
    """Why ``session`` takes no landmarks now (None: it takes them)."""
    name = session.name
    if name in state.active or session.state in ACTIVE_STATES:
        return (f"session {name!r}: is {session.state.value}; landmarks are given before a session's first run "
                "(the running one goes on as it started)")
    if session.results is not None and session.results.n_frames != 0:
        return f"session {name!r}: has tracked results already; create a new session to track from these landmarks"
    if session.state is not SessionState.created:
        return (f"session {name!r}: its run has ended (state {session.state.value}); landmarks are given before "
                "a session's first run: create a new session (a replay into it can play this one's recording)")
    return None


@router.put("/landmarks", response_model=Landmarks, responses={**ERR_400, **ERR_409, **ERR_413, **ERR_507},
            summary="Give the first frame's landmarks for the session's tracking or replay run (before its first run)")
def put_landmarks(name: NameParam, body: LandmarksPut, state: StateDep) -> Landmarks:
    with state.run_lock:  # no run starts between the check and the write
        why = _why_not(state, session_or_404(state, name))
        if why is not None:
            raise HTTPException(409, why)
        try:
            stored = state.store.put_landmarks(name, body.landmarks, body.sigma_mm)
        except StoreError as exc:
            raise http_error(exc) from exc
    state.hub.publish(name, "session", state.store.get(name).model_dump(mode="json"))
    return stored


@router.get("/landmarks", response_model=Landmarks, responses=ERR_409,
            summary="The session's stored landmarks (404 when it has none)")
def get_landmarks(session: SessionDep, state: StateDep) -> Landmarks:
    try:
        stored = state.store.landmarks(session.name)
    except StoreError as exc:
        raise http_error(exc) from exc
    if stored is None:
        raise HTTPException(404, f"session {session.name!r}: has no landmarks (PUT them before its first run)")
    return stored
