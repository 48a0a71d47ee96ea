"""The act fast path (service.serving.fast_path): the act POST, and only it, is answered by the act route's
endpoint ahead of the router, with the route's template for the metrics and the app's own answers to
errors; the rest of the act behaviour is tested through the whole app (test_service_act, _auth)."""

from __future__ import annotations

import asyncio
import json
from types import SimpleNamespace
from typing import Any

import pytest
from fastapi import FastAPI
from starlette.requests import Request
from starlette.responses import PlainTextResponse, Response

from clare_client.protocol import Role
from service.core.errors import ApiError, install_error_handlers
from service.core.security import DEV_PRINCIPAL, Principal
from service.serving import routes as act
from service.serving.fast_path import ActPathMiddleware


class Recorder:
    """The endpoint and the router behind the middleware: each records what reached it."""

    def __init__(self, error: Exception | None = None) -> None:
        self.error = error
        self.endpoint_calls: list[tuple[str, Principal]] = []
        self.router_calls: list[str] = []

    async def endpoint(self, policy: str, request: Request, principal: Principal) -> Response:
        self.endpoint_calls.append((policy, principal))
        if self.error is not None:
            raise self.error
        return PlainTextResponse(f"acted for {policy}")

    async def router(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        self.router_calls.append(scope["path"])
        await PlainTextResponse("router")(scope, receive, send)


def _app() -> SimpleNamespace:
    handlers = FastAPI()
    install_error_handlers(handlers)
    services = SimpleNamespace(auth_enabled=False)  # authenticate admits everyone as the dev principal
    return SimpleNamespace(
        state=SimpleNamespace(services=services), exception_handlers=handlers.exception_handlers
    )


def _call(recorder: Recorder, method: str, path: str, root_path: str = "") -> tuple[int, bytes, dict]:
    middleware = ActPathMiddleware(recorder.router, act.post_route(), recorder.endpoint, Role.robot)
    scope = {
        "type": "http",
        "method": method,
        "path": path,
        "root_path": root_path,
        "headers": [],
        "query_string": b"",
        "app": _app(),
    }
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    asyncio.run(middleware(scope, receive, send))
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return sent[0]["status"], body, scope


def test_the_act_post_reaches_the_endpoint_with_the_route_template_and_no_router() -> None:
    recorder = Recorder()
    status, body, scope = _call(recorder, "POST", "/v1/policies/arm-1/act")
    assert (status, body) == (200, b"acted for arm-1")
    assert recorder.endpoint_calls == [("arm-1", DEV_PRINCIPAL)] and recorder.router_calls == []
    assert scope["route"].path == "/v1/policies/{policy}/act"  # the latency metric's label
    assert scope["path_params"] == {"policy": "arm-1"}


def test_under_a_root_path_the_act_post_is_matched_as_the_router_would() -> None:
    recorder = Recorder()
    status, body, _ = _call(recorder, "POST", "/api/v1/policies/arm/act", root_path="/api")
    assert (status, body) == (200, b"acted for arm")


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", "/v1/policies/arm/act"),
        ("POST", "/v1/policies/arm/act/ws"),
        ("POST", "/v1/policies/arm/actions"),
        ("POST", "/v1/policies/arm/stages"),
        ("POST", "/v1/policies/a/b/act"),
        ("POST", "/v1/policies"),
    ],
)
def test_everything_else_goes_on_to_the_router(method: str, path: str) -> None:
    recorder = Recorder()
    status, body, _ = _call(recorder, method, path)
    assert (status, body) == (200, b"router")
    assert recorder.router_calls == [path] and recorder.endpoint_calls == []


def test_an_api_error_gets_the_apps_own_answer() -> None:
    status, body, _ = _call(
        Recorder(ApiError(404, "unknown_policy", "no policy named 'x'")), "POST", "/v1/policies/x/act"
    )
    assert status == 404
    assert json.loads(body) == {"error": {"code": "unknown_policy", "message": "no policy named 'x'"}}
    status, body, _ = _call(
        Recorder(ApiError(401, "missing_key", "send the key")), "POST", "/v1/policies/x/act"
    )
    assert status == 401 and json.loads(body)["error"]["code"] == "missing_key"


def test_an_unexpected_error_goes_on_up_to_the_server_error_middleware() -> None:
    with pytest.raises(KeyError):
        _call(Recorder(KeyError("bug")), "POST", "/v1/policies/x/act")
