"""No secret in any log: a key sent in a query string (the dashboard's ?key= link, a token parameter)
or in an Authorization header never reaches uvicorn's access log or the service's own log lines."""

from __future__ import annotations

import io
import logging
import socket
import threading
import time
from collections.abc import Iterator

import httpx
import pytest
import uvicorn

from clare_client.protocol import Role
from service.app import create_app
from service.core.config import Settings
from service.core.redaction import REDACTED, SecretFilter, redact
from service.registry.keys import KEY_PREFIX, create_api_key
from service.registry.session import session_scope

SECRET = "s3cr3t-Value-that-must-not-leak"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.mark.parametrize(
    "line",
    [
        f'127.0.0.1:5000 - "GET /dashboard?key={SECRET} HTTP/1.1" 303',
        f"GET /x?a=1&token={SECRET}&b=2",
        f"GET /x?API_KEY={SECRET}",
        f"GET /x?access-token={SECRET}#frag",
        f"GET /x?password={SECRET};session={SECRET}",
        f"Authorization: Bearer {SECRET}",
        f"sent header authorization=bearer {SECRET}",
    ],
)
def test_secrets_in_text_are_masked(line: str) -> None:
    assert SECRET not in redact(line) and REDACTED in redact(line)


def test_ordinary_text_and_other_parameters_stay() -> None:
    for line in ("GET /v1/policies?limit=10&cursor=abc", "sign in with a bearer key", "monkey=1"):
        assert redact(line) == line
    assert redact("GET /x?keyboard=1&key=2") == f"GET /x?keyboard=1&key={REDACTED}"
    key = KEY_PREFIX + "A" * 43
    assert redact(f"key {key} was used") == f"key {REDACTED} was used"


def test_the_filter_masks_arguments_and_keeps_the_record() -> None:
    record = logging.LogRecord(
        "uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s"', ("c", "GET", f"/a?key={SECRET}"), None
    )
    assert SecretFilter().filter(record) is True
    assert record.getMessage() == f'c - "GET /a?key={REDACTED}"'


@pytest.fixture
def served(settings: Settings) -> Iterator[tuple[str, str, io.StringIO]]:
    """The app under uvicorn with uvicorn's own logging configuration (as ``clare serve`` runs it,
    configured after the app was built), its access and error handlers writing into one buffer."""
    app = create_app(settings)
    with session_scope(settings.database_url) as session:
        viewer = create_api_key(session, Role.viewer, "log-test")[1]
        session.commit()
    port = _free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="info")  # configures logging
    buffer = io.StringIO()
    for name in ("uvicorn.access", "uvicorn.error"):
        for handler in logging.getLogger(name).handlers:
            assert isinstance(handler, logging.StreamHandler)
            handler.setStream(buffer)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}", viewer, buffer
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_a_key_in_the_link_or_the_header_is_not_in_the_access_log(
    served: tuple[str, str, io.StringIO],
) -> None:
    url, viewer, buffer = served
    with httpx.Client(base_url=url, follow_redirects=False) as client:
        assert client.get(f"/dashboard?key={viewer}").status_code == 303
        assert client.get(f"/dashboard?key={SECRET}&tab=x").status_code == 401
        assert client.get(f"/healthz?token={SECRET}").status_code == 200
        assert client.get("/v1/policies", headers={"Authorization": f"Bearer {viewer}"}).status_code == 200
    time.sleep(0.2)
    log = buffer.getvalue()
    assert f'"GET /dashboard?key={REDACTED} HTTP/1.1" 303' in log  # the request is logged, masked
    assert f'"GET /dashboard?key={REDACTED}&tab=x HTTP/1.1" 401' in log
    assert f'"GET /healthz?token={REDACTED} HTTP/1.1" 200' in log
    assert '"GET /v1/policies HTTP/1.1" 200' in log
    assert SECRET not in log and viewer not in log and "Bearer" not in log
