"""The service's errors and their HTTP answers.

:class:`ServiceError` is a service that can't start (data folder, bind address, token, rig
configuration); :func:`http_error` maps the store's errors to the status a request gets; the
``ERR_*`` mappings document those answers in the OpenAPI schema (body :class:`ErrorBody`,
``{"detail": "..."}``).
"""

from __future__ import annotations

from fastapi import HTTPException

from rig.service.models import ErrorBody
from rig.service.store import LandmarksUnreadable, SessionExists, SessionNotFound, StoreError

__all__ = ["ServiceError", "http_error", "ERR_400", "ERR_401", "ERR_404", "ERR_409", "ERR_413", "ERR_507"]


class ServiceError(RuntimeError):
    """The service can't start (data folder, bind address without a token, ...)."""


_E = {"model": ErrorBody}
ERR_400 = {400: {**_E, "description": "the body is not valid JSON"}}
ERR_401 = {401: {**_E, "description": "the service demands a token and the request carried none or a wrong one"}}
ERR_404 = {404: {**_E, "description": "no such session (or file)"}}
ERR_409 = {409: {**_E, "description": "the request conflicts with the session's state (running, files present, ...)"}}
ERR_413 = {413: {**_E, "description": "the body is larger than the service takes (max_body_bytes)"}}
ERR_507 = {507: {**_E, "description": "the data folder refused the write (unwritable, full)"}}


def http_error(exc: Exception) -> HTTPException:
    """The HTTP answer to a store error: 404 no such session, 409 it exists (or its landmarks.json is damaged),
    507 the disk refused, 422 a bad value.

    Any other exception is raised again (a bug, not the request's fault: 500).
    """
    if isinstance(exc, SessionNotFound):
        return HTTPException(404, str(exc))
    if isinstance(exc, (SessionExists, LandmarksUnreadable)):
        return HTTPException(409, str(exc))
    if isinstance(exc, StoreError):
        return HTTPException(507, str(exc))
    if isinstance(exc, ValueError):
        return HTTPException(422, str(exc))
    raise exc
