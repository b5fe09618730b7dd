"""The handlers' dependencies (``Annotated``, as FastAPI's examples give them): the state, a session by name.

``StateDep`` is the app's :class:`~rig.service.state.ServiceState`; ``NameParam`` the validated
``{name}`` of the path; ``SessionDep`` the session of that name (404 when there is none), for the
handlers that take nothing else from the request.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi import Path as PathParam

from rig.service.errors import http_error
from rig.service.models import SESSION_NAME_PATTERN, Session
from rig.service.state import ServiceState
from rig.service.store import SessionNotFound

__all__ = ["NameParam", "StateDep", "SessionDep", "get_state", "get_session", "session_or_404"]

NameParam = Annotated[str, PathParam(pattern=SESSION_NAME_PATTERN, max_length=64,
                                     description="session name (letters, digits, '.', '_', '-'; no '..')")]


def get_state(request: Request) -> ServiceState:
    """The app's shared state (``app.state.service``)."""
    return request.app.state.service


StateDep = Annotated[ServiceState, Depends(get_state)]


def session_or_404(state: ServiceState, name: str) -> Session:
    """The session ``name``; HTTP 404 when there is none (422 for a name the store refuses)."""
    try:
        return state.store.get(name)
    except (SessionNotFound, ValueError) as exc:
        raise http_error(exc) from exc


def get_session(name: NameParam, state: StateDep) -> Session:
    """The session of the path's ``{name}`` (404 when there is none)."""
    return session_or_404(state, name)


SessionDep = Annotated[Session, Depends(get_session)]
