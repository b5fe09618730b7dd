"""The service's token: the rule for a valid one and the middleware that demands it on every request.

With a token, every request must carry it: ``Authorization: Bearer <token>``, or ``?token=<token>``
(the dashboard's first page load, which sets an HttpOnly same-site cookie for the page's own
requests and its event stream).
"""

from __future__ import annotations

import contextlib
import hmac
import re
from http.cookies import CookieError, SimpleCookie
from urllib.parse import parse_qs

from fastapi.responses import JSONResponse

__all__ = ["TokenMiddleware", "TOKEN_COOKIE", "token_problem"]

TOKEN_COOKIE = "facetrack_token"
_TOKEN_RE = re.compile(r"[A-Za-z0-9._~+/=-]{8,512}")


def token_problem(token) -> str | None:
    """What is wrong with ``token`` as the service's token (None: nothing)."""
    if isinstance(token, str) and _TOKEN_RE.fullmatch(token):
        return None
    return ("expected at least 8 characters of letters, digits and . _ ~ + / = -, got "
            f"{len(token) if isinstance(token, str) else type(token).__name__} characters")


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
