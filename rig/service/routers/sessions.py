"""``/api/sessions``: create, list and read sessions."""

from __future__ import annotations

from fastapi import APIRouter

from rig.service.deps import SessionDep, StateDep
from rig.service.errors import ERR_400, ERR_401, ERR_404, ERR_409, ERR_413, ERR_507, http_error
from rig.service.models import Session, SessionCreate, SessionList
from rig.service.store import SessionExists, StoreError

__all__ = ["router"]

router = APIRouter(prefix="/api/sessions", tags=["sessions"], responses=ERR_401)


@router.post("", status_code=201, response_model=Session, responses={**ERR_400, **ERR_409, **ERR_413, **ERR_507},
             summary="Create a session")
def create_session(body: SessionCreate, state: StateDep) -> Session:
    try:
        session = state.store.create(body.name, body.description)
    except (SessionExists, StoreError, ValueError) as exc:
        raise http_error(exc) from exc
    state.hub.publish(session.name, "session", session.model_dump(mode="json"))
    return session


@router.get("", response_model=SessionList, summary="List the sessions, oldest first")
def list_sessions(state: StateDep) -> SessionList:
    return SessionList(sessions=state.store.list())


@router.get("/{name}", response_model=Session, responses=ERR_404, summary="One session: state, runs, files")
def get_session(session: SessionDep) -> Session:
    return session
