"""ASGI middleware: trusted hosts and security headers, uploads authorised before their body is read,
request body limits (declared and streamed), HEAD answered as GET, and per-route latency."""

from __future__ import annotations

import json
import time
from collections.abc import Callable

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from clare_client.protocol import Role
from service.api.deps import Services, authenticate, bearer_key
from service.core.errors import ApiError, error_body
from service.core.metrics import Metrics


class BodyTooLarge(Exception):
    """Raised from ``receive`` once the streamed body passes the limit."""


async def _send_error(
    send: Send, status: int, code: str, message: str, extra: list[tuple[bytes, bytes]] | None = None
) -> None:
    body = json.dumps(error_body(code, message)).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers + (extra or [])})
    await send({"type": "http.response.body", "body": body})


class HostAndHeadersMiddleware:
    """Refuses a Host header outside ``trusted`` (400 ``untrusted_host``; ``*`` trusts any, and
    ``*.example.com`` its subdomains) and gives every response ``X-Content-Type-Options: nosniff`` and,
    unless the route chose its own, ``Cache-Control: no-store``: answers carry keys, models and
    private data that no shared cache may keep."""

    def __init__(self, app: ASGIApp, trusted: list[str]) -> None:
        self.app = app
        self.trusted = trusted

    def _trusts(self, host: str) -> bool:
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        name = name.lower()
        return any(
            pattern == "*" or pattern == name or (pattern.startswith("*.") and name.endswith(pattern[1:]))
            for pattern in self.trusted
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                names = {name.lower() for name, _ in headers}
                headers.append((b"x-content-type-options", b"nosniff"))
                if b"cache-control" not in names:
                    headers.append((b"cache-control", b"no-store"))
                message = {**message, "headers": headers}
            await send(message)

        if not self._trusts(_header(scope, b"host") or ""):
            message = "the Host header names no host this API serves"
            await _send_error(with_headers, 400, "untrusted_host", message)
            return
        await self.app(scope, receive, with_headers)


class UploadGateMiddleware:
    """Answers an upload whose key is missing, wrong or under-privileged before one byte of its body
    is read: FastAPI parses a multipart body, spooling it to disk, before any route dependency runs.
    ``role_for(scope)`` names the role an upload needs, None for requests that are not uploads (the
    route's own dependency checks those, and checks uploads again, from the key cache)."""

    def __init__(self, app: ASGIApp, role_for: Callable[[Scope], Role | None]) -> None:
        self.app = app
        self.role_for = role_for

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        role = self.role_for(scope) if scope["type"] == "http" else None
        if role is None:
            await self.app(scope, receive, send)
            return
        svc: Services = scope["app"].state.services
        try:
            await authenticate(svc, bearer_key(_header(scope, b"authorization")), role)
        except ApiError as error:
            extra = [(b"www-authenticate", b"Bearer")] if error.status == 401 else None
            await _send_error(send, error.status, error.code, error.message, extra)
            return
        await self.app(scope, receive, send)


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


class BodyLimitMiddleware:
    """Rejects a body larger than ``limit_for(scope)`` bytes: up front from Content-Length, or as soon as
    the streamed bytes cross it (chunked uploads, lying headers). Whatever the app answered to the
    aborted read is replaced by one 413 ``body_too_large``."""

    def __init__(self, app: ASGIApp, limit_for: Callable[[Scope], int]) -> None:
        self.app = app
        self.limit_for = limit_for

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope)
        declared = _content_length(scope)
        message = f"request body exceeds the limit of {limit} bytes"
        if declared is not None and declared > limit:
            await _send_error(send, 413, "body_too_large", message)
            return
        received = 0
        exceeded = False
        started = False

        async def limited_receive() -> Message:
            nonlocal received, exceeded
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    exceeded = True
                    raise BodyTooLarge(received)
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if exceeded:
                return  # the app's answer to the aborted read is replaced below
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except Exception:
            if not exceeded:
                raise
        if exceeded and not started:
            await _send_error(send, 413, "body_too_large", message)


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


class HeadAsGetMiddleware:
    """HEAD answered wherever GET is, as GET without the body: FastAPI's routes take only the methods
    they declare, so HEAD got 405 although the 405's own Allow header (HTTP too) lists it."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return

        async def headers_only(message: Message) -> None:
            if message["type"] == "http.response.body":
                message = {**message, "body": b""}
            await send(message)

        scope["method"] = "GET"  # in place, so the router's match reaches the latency middleware
        try:
            await self.app(scope, receive, headers_only)
        finally:
            scope["method"] = "HEAD"


class LatencyMiddleware:
    """Observes every request in ``clare_http_request_duration_seconds`` under its route template
    (``/v1/policies/{policy}``), never the raw path, so label cardinality stays bounded."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def recording_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, recording_send)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.request_latency.labels(scope["method"], template, str(status)).observe(
                time.perf_counter() - start
            )
