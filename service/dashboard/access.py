"""Who may read the dashboard: a viewer (or any role that grants viewing) with a key a person can use
from a browser.

A browser cannot send ``Authorization`` headers from a link, so a key is accepted through the login
form (a POST, the documented way) or once as ``?key=`` (then removed from the address bar by a
redirect, but by then written into the browser's history; the access log masks it,
service.core.redaction); either opens a
server-side session (service.dashboard.sessions) whose random token, never the key, is the HttpOnly
cookie. Scripts may still send the bearer header. In dev-no-auth mode the dashboard is open."""

from __future__ import annotations

from collections.abc import Callable
from urllib.parse import urlencode

from fastapi import Request
from fastapi.concurrency import run_in_threadpool
from starlette.responses import RedirectResponse, Response

from clare_client.protocol import Role
from service.api.deps import Services
from service.core.security import DEV_PRINCIPAL, Principal, allows
from service.dashboard import sessions
from service.registry.keys import KeyCache

COOKIE = "clare_dashboard_session"
COOKIE_PATH = "/dashboard"
COOKIE_MAX_AGE_S = sessions.SESSION_S


class DashboardResponse(Exception):
    """Raised by the access check when the answer is not the page: a login page, a refusal, a redirect."""

    def __init__(self, response: Response) -> None:
        super().__init__(response.status_code)
        self.response = response


def safe_next(target: str | None) -> str:
    """Only a dashboard path may be the target of a redirect (no open redirect to another site)."""
    if not target or not target.startswith(COOKIE_PATH) or target.startswith("//") or "\\" in target:
        return COOKIE_PATH
    return target


async def principal_for(svc: Services, key: str) -> Principal | None:
    principal = svc.keys.cached(key)
    if principal is KeyCache.MISS:
        principal = await run_in_threadpool(svc.keys.lookup, svc.session_factory, key)
    return principal


async def signed_in(response: Response, request: Request, principal: Principal) -> Response:
    """``response`` with the cookie of a new session for ``principal``."""
    svc: Services = request.app.state.services
    token = await run_in_threadpool(sessions.open_session, svc.session_factory, principal)
    response.set_cookie(
        COOKIE,
        token,
        max_age=COOKIE_MAX_AGE_S,
        path=COOKIE_PATH,
        httponly=True,
        samesite="strict",
        secure=request.url.scheme == "https",
    )
    return response


def _without_key(request: Request) -> str:
    query = [(k, v) for k, v in request.query_params.multi_items() if k != "key"]
    return request.url.path + (f"?{urlencode(query)}" if query else "")


Refusal = Callable[[int, str], Response]


async def check(request: Request, denied: Refusal, login: Refusal | None = None) -> Principal:
    """The caller's principal if it may view; otherwise raises DashboardResponse.

    ``denied(status, message)`` builds the refusal; a page passes a login page for 401s."""
    svc: Services = request.app.state.services
    if not svc.auth_enabled:
        return DEV_PRINCIPAL
    header = request.headers.get("authorization", "")
    from_query = request.query_params.get("key")
    if header.lower().startswith("bearer "):
        key, source = header[7:].strip(), "header"
    elif from_query:
        key, source = from_query, "query"
    else:
        key, source = request.cookies.get(COOKIE, ""), "cookie"
    build = login or denied
    if not key:
        raise DashboardResponse(
            build(401, "sign in with an API key of a role that may read (viewer, operator, admin)")
        )
    if source == "cookie":
        principal = await run_in_threadpool(sessions.principal_of, svc.session_factory, key)
    else:
        principal = await principal_for(svc, key)
    if principal is None:
        what = (
            "the session has ended; sign in again"
            if source == "cookie"
            else "that API key is unknown or revoked"
        )
        response = build(401, what)
        if source == "cookie":
            response.delete_cookie(COOKIE, path=COOKIE_PATH)
        raise DashboardResponse(response)
    if not allows(principal.role, Role.viewer):
        raise DashboardResponse(denied(403, f"a {principal.role.value} key may not read the dashboard"))
    if source == "query" and request.method == "GET":
        # Move the key out of the address bar (history, screenshots, Referer); the cookie holds a session.
        raise DashboardResponse(
            await signed_in(RedirectResponse(_without_key(request), 303), request, principal)
        )
    return principal
