"""The server's own limits, against a real ``clare serve`` on loopback (docs/deploy.md, "HTTP limits"):
a huge unfinished header is cut without stalling other clients, headers and bodies sent a byte a
second are cut at their deadline, and idle connections beyond the bound are refused and the rest
closed, so they cannot exhaust the process's file descriptors."""

from __future__ import annotations

import resource
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import closing, suppress
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from service.core.config import Settings
from tests.test_worker_serve import _free_port, _healthy
from tests.test_worker_support import wait_for, worker_env

HEADER_TIMEOUT_S = 2.0
BODY_TIMEOUT_S = 2.0
MAX_CONNECTIONS = 40
SLACK_S = 2.0  # the deadline is checked twice a second; a loaded machine answers a little late


@dataclass
class Server:
    port: int
    log: Path
    process: subprocess.Popen[bytes]

    def connect(self) -> socket.socket:
        return socket.create_connection(("127.0.0.1", self.port), timeout=10)


def _start(settings: Settings, tmp_path: Path, nofile: int | None = None, **extra: str) -> Server:
    port, log = _free_port(), tmp_path / "serve.log"
    command = [sys.executable, "-c", "from clare_cli import app; app()", "serve", "--port", str(port)]
    command += ["--no-worker", "--dev-no-auth", "--header-timeout", str(HEADER_TIMEOUT_S)]
    command += ["--body-timeout", str(BODY_TIMEOUT_S)]
    env = worker_env(settings, **extra)

    def limit_files() -> None:
        if nofile is not None:
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

    process = subprocess.Popen(
        command,
        env=env,
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
        preexec_fn=limit_files,
    )
    server = Server(port, log, process)
    wait_for(lambda: _healthy(port), 120, "clare serve to answer", log)
    return server


@pytest.fixture(name="server")
def server_fixture(settings: Settings, tmp_path: Path) -> Iterator[Server]:
    server = _start(settings, tmp_path, CLARE_HTTP_MAX_CONNECTIONS=str(MAX_CONNECTIONS))
    yield server
    _stop(server)


def _stop(server: Server) -> None:
    server.process.terminate()
    try:
        server.process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        server.process.kill()
        server.process.wait()


def _closed_within(sock: socket.socket, seconds: float, trickle: bytes = b"") -> float | None:
    """Seconds until the server closes ``sock`` while ``trickle`` is sent a byte a second (None: it
    stayed open for ``seconds``)."""
    start = time.monotonic()
    sock.settimeout(1.0)
    position = 0
    while time.monotonic() - start < seconds:
        try:
            if trickle:
                sock.sendall(trickle[position % len(trickle) : position % len(trickle) + 1])
                position += 1
            data = sock.recv(65536)
            if not data or b"\r\n" in data:  # closed, or answered (408/503) on the way to closing
                return time.monotonic() - start
        except TimeoutError:
            continue
        except OSError:  # reset or broken pipe: closed
            return time.monotonic() - start
    return None


def _healthz_s(port: int) -> float:
    start = time.monotonic()
    response = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=30)
    assert response.status_code == 200
    return time.monotonic() - start


@pytest.mark.slow
def test_a_64_mib_unfinished_header_does_not_stall_other_clients(server: Server) -> None:
    sent = [0]
    done = threading.Event()

    def stream() -> None:
        with suppress(OSError), closing(server.connect()) as sock:
            sock.sendall(b"GET /healthz HTTP/1.1\r\nhost: localhost\r\nx-big: ")
            block = b"a" * (1 << 20)
            while sent[0] < 64 << 20 and not done.is_set():
                sock.sendall(block)
                sent[0] += len(block)
        done.set()

    thread = threading.Thread(target=stream, daemon=True)
    thread.start()
    wait_for(lambda: sent[0] > 0 or done.is_set(), 10, "the header to start streaming")
    latencies = [_healthz_s(server.port) for _ in range(5)]
    done.set()
    thread.join(timeout=30)
    assert max(latencies) < 1.0, latencies
    assert sent[0] < 64 << 20, "the server read a 64 MiB header to its end"


@pytest.mark.slow
def test_headers_at_one_byte_a_second_are_cut_at_the_header_timeout(server: Server) -> None:
    with closing(server.connect()) as sock:
        elapsed = _closed_within(
            sock, HEADER_TIMEOUT_S + 10, b"GET /healthz HTTP/1.1\r\nx-slow: " + b"a" * 100
        )
    assert elapsed is not None and elapsed <= HEADER_TIMEOUT_S + SLACK_S, elapsed


@pytest.mark.slow
def test_a_body_at_one_byte_a_second_is_cut_at_the_body_timeout(server: Server) -> None:
    with closing(server.connect()) as sock:
        sock.sendall(
            b"POST /v1/policies HTTP/1.1\r\nhost: localhost\r\ncontent-type: application/json\r\n"
            b"content-length: 100000\r\n\r\n"
        )
        elapsed = _closed_within(sock, BODY_TIMEOUT_S + 10, b'{"name": "' + b"a" * 100)
    assert elapsed is not None and elapsed <= BODY_TIMEOUT_S + SLACK_S, elapsed
    assert "Traceback" not in server.log.read_text()


@pytest.mark.slow
def test_idle_connections_beyond_the_bound_are_refused_and_the_rest_closed(server: Server) -> None:
    sockets = [server.connect() for _ in range(MAX_CONNECTIONS + 10)]
    try:
        refused = [sock for sock in sockets if _closed_within(sock, 0.5) is not None]
        assert len(refused) >= 10, len(refused)  # beyond the bound: answered 503 and closed at once
        kept = [sock for sock in sockets if sock not in refused]
        elapsed = [_closed_within(sock, HEADER_TIMEOUT_S + SLACK_S) for sock in kept]
        assert all(e is not None for e in elapsed), elapsed  # idle: closed at the header timeout
        assert _healthz_s(server.port) < 1.0
    finally:
        for sock in sockets:
            sock.close()


@pytest.mark.slow
def test_idle_connections_cannot_exhaust_the_open_file_limit(settings: Settings, tmp_path: Path) -> None:
    """With 256 open files allowed and the default bound (1,000), the bound drops below the limit:
    300 idle connections leave the process able to open files, and it answers again once they are
    closed at the header timeout."""
    server = _start(settings, tmp_path, nofile=256)
    sockets = []
    try:
        sockets = [server.connect() for _ in range(300)]
        time.sleep(HEADER_TIMEOUT_S + SLACK_S)
        wait_for(lambda: _healthy(server.port), 10, "an answer after the idle connections closed")
        assert server.process.poll() is None
        assert "Too many open files" not in server.log.read_text()
    finally:
        for sock in sockets:
            sock.close()
        _stop(server)


@pytest.mark.slow
def test_an_act_socket_outlives_the_header_and_body_timeouts(server: Server) -> None:
    """The deadlines end at the upgrade: a websocket idle past both still answers."""
    import json

    from websockets.sync.client import connect

    from tests.test_service_support import STATE_SCHEMA, TINY

    policies = f"http://127.0.0.1:{server.port}/v1/policies"
    wait_for(lambda: httpx.get(policies, timeout=5).status_code == 200, 120, "the API behind the shell")
    body = {"name": "arm", "feature_schema": STATE_SCHEMA.to_dict(), "preset": "tiny", "overrides": TINY}
    created = httpx.post(f"http://127.0.0.1:{server.port}/v1/policies", json=body, timeout=120)
    assert created.status_code == 201, created.text
    with connect(f"ws://127.0.0.1:{server.port}/v1/policies/arm/act/ws", open_timeout=30) as socket:
        socket.recv(timeout=60)  # the metadata frame
        time.sleep(max(HEADER_TIMEOUT_S, BODY_TIMEOUT_S) + SLACK_S)
        request = {"observation": {"observation.state": [0.1, -0.2, 0.3, 0.0]}, "task": "push", "seed": 1}
        socket.send(json.dumps(request))
        answer = json.loads(socket.recv(timeout=60))
    assert len(answer["actions"]) > 0, answer
