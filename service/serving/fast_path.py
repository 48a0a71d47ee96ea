"""POST /v1/policies/{policy}/act served ahead of the router, by the act route's own endpoint.

A robot acts tens of times a second and every act waits for its answer, so the HTTP edge's cost is
paid on each control step. FastAPI's router and dependency resolution take about 0.4-0.5 ms of each
act on the project's CPU (measured with the caches a 20-50 ms model call leaves cold), as much as
the rest of the HTTP edge together. So this middleware, innermost of the app's own, matches the act
route's path with the route's own pattern, checks the robot's key as the route's dependency would,
and calls the route's endpoint (``service.serving.routes.act``) itself; an error is answered by the
app's exception handler for it, as the router would have. The APIRoute stays registered: it is the
act operation of the OpenAPI document and declares the role the key must hold. Everything outside
this middleware (host check, security headers, body limits, the latency metric under the route's
template) applies to act as to any route.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

from fastapi.routing import APIRoute
from starlette.requests import Request
from starlette.responses import Response
from starlette.types import ASGIApp, Receive, Scope, Send

from clare_client.protocol import Role
from service.api.deps import Services, authenticate, bearer_key
from service.core.security import Principal

Endpoint = Callable[[str, Request, Principal], Awaitable[Response]]
Handler = Callable[[Request, Exception], Awaitable[Response]]


class ActPathMiddleware:
    """Serves requests that ``route`` (a POST with one path parameter, ``policy``) matches with
    ``endpoint`` after checking the caller holds ``role``; passes everything else on."""

    def __init__(self, app: ASGIApp, route: APIRoute, endpoint: Endpoint, role: Role) -> None:
        self.app = app
        self.route = route
        self.endpoint = endpoint
        self.role = role

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "POST":
            await self.app(scope, receive, send)
            return
        match = self.route.path_regex.fullmatch(_route_path(scope))
        if match is None:
            await self.app(scope, receive, send)
            return
        policy = self.route.param_convertors["policy"].convert(match["policy"])
        scope["route"] = self.route  # the latency metric's label is the route's template
        scope["path_params"] = {"policy": policy}
        request = Request(scope, receive)
        try:
            svc: Services = scope["app"].state.services
            principal = await authenticate(svc, bearer_key(request.headers.get("authorization")), self.role)
            response = await self.endpoint(policy, request, principal)
        except Exception as error:
            handler = _handler_for(scope["app"].exception_handlers, error)
            if handler is None:
                raise
            response = await handler(request, error)
        await response(scope, receive, send)


def _route_path(scope: Scope) -> str:
    """The path the router would match: the request's path without the app's root path."""
    path: str = scope["path"]
    root: str = scope.get("root_path", "")
    return path[len(root) :] if root and path.startswith(root) else path


def _handler_for(handlers: dict[Any, Handler], error: Exception) -> Handler | None:
    """The app's handler for the most specific class of ``error`` it has one for, as the router's
    exception middleware picks it; None for an unexpected error, which goes on up to the server-error
    middleware (its 500 and its log) as it does from any route."""
    for cls in type(error).__mro__:
        if cls is Exception:
            return None
        if cls in handlers:
            return handlers[cls]
    return None
