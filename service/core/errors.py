"""One error shape for every failure, ``{"error": {"code": ..., "message": ...}}``, with stable codes."""

from __future__ import annotations

import logging
import re
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match

from clare.data.errors import DatasetError
from service.core.outage import registry_outage

log = logging.getLogger("clare.service")

# DatasetError codes that mean "too big" rather than "wrong".
_DATASET_STATUS = {"too_large": 413}

_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "body_too_large",
    415: "unsupported_media_type",
    422: "validation_error",
}


class ApiError(Exception):
    """Raised anywhere below a route; the handler turns it into the error shape with ``status``."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message


# An absolute path of two or more components: a file on the server (API routes are kept, below).
_PATH = re.compile(r"(?<![\w.:/~-])/(?:[^\s'\"()<>,;:/]+/)+[^\s'\"()<>,;:/]*")
_ROUTES = ("/v1/", "/dashboard", "/healthz", "/readyz", "/metrics", "/docs", "/openapi.json")
_METHODS = ("DELETE", "GET", "PATCH", "POST", "PUT")
# How many seconds a client should wait before retrying a 503 of an unreachable registry.
RETRY_AFTER_S = 5
# The status a request whose client went away is counted under (nginx's "client closed request").
CLIENT_CLOSED = 499


def scrub_paths(message: str) -> str:
    """``message`` with every server file path replaced by its last component: a reader's or
    parser's complaint names the file the client sent, never where the server keeps it."""

    def keep_name(match: re.Match[str]) -> str:
        path = match.group(0)
        if path.startswith(_ROUTES):
            return path
        return path.rstrip("/").rsplit("/", 1)[-1] or path

    return _PATH.sub(keep_name, message)


def registry_unreachable(error: BaseException) -> bool:
    """True for a database error that says the registry cannot be reached (down, restarting, the
    connection cut or the pool exhausted), as opposed to a query the database refused."""
    if isinstance(error, OperationalError | InterfaceError | PoolTimeout):
        return True
    return isinstance(error, DBAPIError) and bool(error.connection_invalidated)


def error_body(code: str, message: str) -> dict[str, Any]:
    """The one error shape; the message never carries a server path."""
    return {"error": {"code": code, "message": scrub_paths(message)}}


def error_response(
    status: int, code: str, message: str, headers: dict[str, str] | None = None
) -> JSONResponse:
    return JSONResponse(error_body(code, message), status_code=status, headers=headers)


def _describe(errors: list[Any]) -> str:
    parts = []
    for error in errors[:5]:
        where = ".".join(str(p) for p in error.get("loc", ()) if p != "body")
        parts.append(f"{where or 'body'}: {error.get('msg', 'invalid')}")
    return "; ".join(parts)


def allowed_methods(request: Request) -> list[str]:
    """Every method some route takes at the request's path: the router names only the first route
    whose path matched (``POST /v1/policies``), although another takes GET there."""
    routes = request.app.router.routes
    methods = [
        method
        for method in _METHODS
        if any(route.matches({**request.scope, "method": method})[0] == Match.FULL for route in routes)
    ]
    return [*methods, "HEAD"] if "GET" in methods else methods


def _client_gone(request: Request) -> Response:
    """The client disconnected before its request was read: nobody to answer, and no server error."""
    log.info("client went away during %s %s", request.method, request.url.path)
    return Response(status_code=CLIENT_CLOSED)


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ClientDisconnect)
    async def _disconnected(request: Request, _error: ClientDisconnect) -> Response:
        return _client_gone(request)

    @app.exception_handler(ApiError)
    async def _api_error(_request: Request, error: ApiError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if error.status == 401 else None
        return error_response(error.status, error.code, error.message, headers)

    @app.exception_handler(DatasetError)
    async def _dataset_error(_request: Request, error: DatasetError) -> JSONResponse:
        return error_response(_DATASET_STATUS.get(error.code, 422), error.code, error.message)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request: Request, error: RequestValidationError) -> JSONResponse:
        return error_response(422, "validation_error", _describe(list(error.errors())))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, error: StarletteHTTPException) -> Response:
        if isinstance(error.__cause__, ClientDisconnect):  # FastAPI's "error parsing the body"
            return _client_gone(request)
        code = _HTTP_CODES.get(error.status_code, "http_error")
        headers = dict(error.headers or {})  # WWW-Authenticate on a 401, the router's Allow on a 405
        if error.status_code == 405:
            headers["Allow"] = ", ".join(allowed_methods(request))
        return error_response(error.status_code, code, str(error.detail), headers or None)

    @app.exception_handler(DBAPIError)
    @app.exception_handler(PoolTimeout)
    async def _registry_down(request: Request, error: Exception) -> JSONResponse:
        if not registry_unreachable(error):
            return await _unexpected(request, error)
        # The registry (or the connection to it) failed: retryable, and no bug of the request's. Logged
        # once per outage (service.core.outage), not once per request.
        registry_outage.failed(f"{request.method} {request.url.path}", error)
        return error_response(
            503,
            "registry_unavailable",
            "the registry database cannot be reached; retry shortly",
            {"Retry-After": str(RETRY_AFTER_S)},
        )

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, error: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(500, "internal_error", f"internal error ({type(error).__name__})")
