"""The service's token: the rule for a valid one and the middleware that demands it on every request.

With a token, every request must carry it: ``Authorization: Bearer <token>``, or the HttpOnly
same-site cookie that the dashboard's first page load sets. That load is the one place a token may
come in the URL (``/?token=<token>``, a link a person can open): it is answered with a redirect to
``/`` without it, setting the cookie, so the token stays out of the browser's history, the page's
own requests and the logs of what comes next. Anywhere else ``?token=`` counts for nothing.
"""

from __future__ import annotations

import contextlib
import hmac
import re
from http.cookies import CookieError, SimpleCookie
from urllib.parse import parse_qsl, urlencode

from fastapi.responses import JSONResponse, RedirectResponse

__all__ = ["TokenMiddleware", "TOKEN_COOKIE", "DASHBOARD_PATH", "token_problem"]

TOKEN_COOKIE = "facetrack_token"
DASHBOARD_PATH = "/"  #: the page whose first load may carry ?token=
_TOKEN_RE = re.compile(r"[A-Za-z0-9._~+/=-]{8,512}")


def token_problem(token) -> str | None:
    """What is wrong with ``token`` as the service's token (None: nothing)."""
    if isinstance(token, str) and _TOKEN_RE.fullmatch(token):
        return None
    return ("expected at least 8 characters of letters, digits and . _ ~ + / = -, got "
            f"{len(token) if isinstance(token, str) else type(token).__name__} characters")


class TokenMiddleware:
    """Pure ASGI middleware: every request carries the token (Bearer or the cookie; ``/?token=`` once)."""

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
        query = parse_qsl(scope.get("query_string", b"").decode("latin-1"), keep_blank_values=True)
        in_url = next((v for k, v in query if k == "token"), None)
        cookie = None
        if "cookie" in headers:
            jar = SimpleCookie()
            with contextlib.suppress(CookieError):
                jar.load(headers["cookie"])
            if TOKEN_COOKIE in jar:
                cookie = jar[TOKEN_COOKIE].value
        first_load = scope["type"] == "http" and scope.get("method") == "GET" and scope.get("path") == DASHBOARD_PATH
        if in_url is not None and first_load and (self._check(in_url) or self._check(bearer) or self._check(cookie)):
            return await self._strip(scope, receive, send, query, set_cookie=not self._check(cookie))
        if self._check(bearer) or self._check(cookie):
            return await self.app(scope, receive, send)
        if in_url is not None and not first_load:
            why = "a token in the URL counts only on the dashboard's first page load (/?token=<token>)"
        else:
            why = "wrong token" if (bearer or in_url or cookie) else "no token"
        response = JSONResponse({"detail": f"unauthorized: {why}; this service demands its token as "
                                 "'Authorization: Bearer <token>' (or, to open the dashboard, "
                                 "'/?token=<token>')"}, status_code=401,
                                headers={"WWW-Authenticate": "Bearer"})
        await response(scope, receive, send)

    async def _strip(self, scope, receive, send, query: list, set_cookie: bool) -> None:
        """The dashboard's first load: a redirect to the page without the token (setting the cookie)."""
        rest = urlencode([(k, v) for k, v in query if k != "token"])
        headers = {"Cache-Control": "no-store", "Referrer-Policy": "no-referrer"}
        response = RedirectResponse(DASHBOARD_PATH + (f"?{rest}" if rest else ""), status_code=303, headers=headers)
        if set_cookie:
            response.set_cookie(TOKEN_COOKIE, self.token.decode(), httponly=True, samesite="strict", path="/")
        await response(scope, receive, send)
