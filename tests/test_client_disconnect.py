"""A client that goes away in the middle of its request body is no server error: nothing is logged
as unhandled, and ``clare_http_request_duration_seconds`` counts it as 499, never as 500."""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import pytest

from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
    post_scope,
)

BOUNDARY = b"cut"
MULTIPART = (
    b'--cut\r\ncontent-disposition: form-data; name="file"; filename="demos.hdf5"\r\n'
    b"content-type: application/octet-stream\r\n\r\n" + b"\x89HDF" * 1000
)


def _cut_short(app: Any, path: str, headers: list[tuple[bytes, bytes]], first: bytes) -> int | None:
    """POST ``path`` straight through ASGI, sending ``first`` and then disconnecting; the status the
    app tried to answer with (None: none)."""
    sent: list[dict[str, Any]] = []
    messages = [{"type": "http.request", "body": first, "more_body": True}, {"type": "http.disconnect"}]

    async def receive() -> dict[str, Any]:
        if len(messages) > 1:
            return messages.pop(0)
        await asyncio.sleep(0)
        return messages[0]

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    scope = post_scope(path, [(b"content-length", b"1000000"), *headers])
    asyncio.run(app(scope, receive, send))
    return next((m["status"] for m in sent if m["type"] == "http.response.start"), None)


@pytest.mark.parametrize(
    ("path", "role", "content_type", "first"),
    [
        ("/v1/policies/arm/datasets", "operator", b"multipart/form-data; boundary=cut", MULTIPART),
        ("/v1/policies/arm/act", "robot", b"application/json", b'{"observation": {"observation.state": ['),
        ("/v1/policies", "admin", b"application/json", b'{"name": "other", "preset": '),
    ],
    ids=["upload", "act", "create-policy"],
)
def test_a_client_that_disconnects_mid_body_is_no_500(
    api: Api, caplog: pytest.LogCaptureFixture, path: str, role: str, content_type: bytes, first: bytes
) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    headers = [(b"authorization", f"Bearer {api.keys[role]}".encode()), (b"content-type", content_type)]
    with caplog.at_level(logging.INFO):
        status = _cut_short(api.app, path, headers, first)
    assert status == 499
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], caplog.text
    assert "Traceback" not in caplog.text
    metrics = api.request("GET", "/metrics", role="viewer").text
    template = path.replace("/arm/", "/{policy}/")
    lines = [line for line in metrics.splitlines() if "clare_http_request_duration_seconds_count" in line]
    mine = [line for line in lines if f'path="{template}"' in line or f'route="{template}"' in line]
    assert [line for line in mine if 'status="499"' in line], lines
    assert not [line for line in mine if 'status="500"' in line], lines
