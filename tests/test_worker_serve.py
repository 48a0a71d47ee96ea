"""`clare serve` on the embedded default runs a worker process beside the API and stops it on exit."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.core.config import Settings
from tests.test_worker_support import wait_for, worker_env
from worker.app import make_celery


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _healthy(port: int) -> bool:
    try:
        return httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


@contextmanager
def on_loopback(app: Any) -> Iterator[int]:
    """``app`` served by uvicorn in a thread on a free loopback port (websockets need a real socket),
    as that port, until the block ends."""
    import uvicorn

    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for(lambda: _healthy(port), 30, "the test server")
    try:
        yield port
    finally:
        server.should_exit = True
        thread.join(30)


def _built(port: int) -> bool:
    """True once the API behind `clare serve`'s starting shell answers (a key is asked for, not 503)."""
    try:
        return httpx.get(f"http://127.0.0.1:{port}/v1/policies", timeout=2).status_code == 401
    except httpx.HTTPError:
        return False


@pytest.mark.celery
@pytest.mark.slow
def test_serve_starts_an_embedded_worker_and_stops_it_on_exit(settings: Settings, tmp_path: Path) -> None:
    port, log = _free_port(), tmp_path / "serve.log"
    command = [sys.executable, "-c", "from clare_cli import app; app()", "serve", "--port", str(port)]
    serve = subprocess.Popen(
        command,
        env=worker_env(settings),
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        wait_for(lambda: _healthy(port), 90, "the API to answer", log)
        worker_pid = make_celery(settings).send_task("clare.ping").get(timeout=90)["pid"]
        assert worker_pid not in (serve.pid, os.getpid()) and _alive(worker_pid)
        serve.send_signal(signal.SIGTERM)
        assert serve.wait(timeout=60) == 0, log.read_text()[-3000:]
        wait_for(lambda: not _alive(worker_pid), 30, "the embedded worker to stop", log)
    finally:
        if serve.poll() is None:
            os.killpg(serve.pid, signal.SIGKILL)
            serve.wait()


def test_serve_without_a_worker_on_request_or_off_the_embedded_broker(
    settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    import uvicorn

    from clare_cli import serve as serve_module

    started: list[Settings] = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **_: None)
    monkeypatch.setattr(serve_module, "start_embedded_worker", lambda s: started.append(s))
    serve_module.serve(host="127.0.0.1", port=0, dev_no_auth=False, worker=False)
    assert started == []
    monkeypatch.setattr(
        serve_module, "get_settings", lambda: settings.model_copy(update={"broker_url": "redis://x"})
    )
    serve_module.serve(host="127.0.0.1", port=0, dev_no_auth=False, worker=True)
    assert started == []
