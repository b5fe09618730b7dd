"""What the service takes from a request: a bounded body, and validation errors that never echo the input.

:class:`BodyLimitMiddleware` answers 413 to a body over the limit, before any handler reads it (by its
``Content-Length``, or as a chunked body's bytes come in). :func:`validation_error_handler` answers a
request that fails validation with 422 and FastAPI's error format (``{"detail": [{"loc", "msg",
"type"}]}``), naming each field and what was wrong with it but not the value that came: an echo can
be megabytes long, and a NaN or an infinity (which Python's JSON reader takes) can't even be encoded
back as JSON.
"""

from __future__ import annotations

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

__all__ = ["BodyLimitMiddleware", "validation_error_handler", "DEFAULT_MAX_BODY_BYTES"]

#: bytes of a request body the service takes by default (its bodies are a few hundred bytes)
DEFAULT_MAX_BODY_BYTES = 64 * 1024


def _too_large(limit: int) -> JSONResponse:
    return JSONResponse({"detail": f"body: expected at most {limit} bytes, got more"}, status_code=413,
                        headers={"Connection": "close"})


class BodyLimitMiddleware:
    """Pure ASGI middleware: 413 for a request body of more than ``max_bytes``."""

    def __init__(self, app, max_bytes: int = DEFAULT_MAX_BODY_BYTES):
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = next((v for k, v in scope.get("headers", []) if k.lower() == b"content-length"), None)
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                declared = self.max_bytes + 1  # the server's parser refuses these first
            if declared > self.max_bytes:
                return await _too_large(self.max_bytes)(scope, receive, send)
            return await self.app(scope, receive, send)
        # No length given (a chunked body, or none): read it here, up to the limit, and hand it on whole.
        chunks, total = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            body = message.get("body", b"")
            total += len(body)
            if total > self.max_bytes:
                return await _too_large(self.max_bytes)(scope, receive, send)
            chunks.append(body)
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()  # then what the connection says (a disconnect, for a stream's end)

        return await self.app(scope, replay, send)


async def validation_error_handler(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 naming each field that failed and why, without the input that came."""
    detail = [{"loc": [part if isinstance(part, (str, int)) else str(part) for part in error.get("loc", ())],
               "msg": str(error.get("msg", "")), "type": str(error.get("type", ""))} for error in exc.errors()]
    return JSONResponse({"detail": detail}, status_code=422)
