"""`clare serve` answers /healthz before the API is imported and built, says 503 starting meanwhile,
and then serves the real app (its lifespan run, so its models warm); a build that fails stops it."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import httpx
import pytest

from service.core.config import Settings
from service.starting import StartingApp
from tests.test_worker_serve import _built, _free_port
from tests.test_worker_support import wait_for, worker_env

# `clare serve`, with the import of service.app held back until the file argv[1] exists: whatever
# answers before that answers without the API's imports (torch, the web stack, the registry).
GATED_SERVE = textwrap.dedent(
    """
    import importlib.abc, importlib.machinery, os, sys, time

    class Gated(importlib.abc.Loader):
        def __init__(self, loader):
            self.loader = loader

        def create_module(self, spec):
            return self.loader.create_module(spec)

        def exec_module(self, module):
            while not os.path.exists(sys.argv[1]):
                time.sleep(0.05)
            self.loader.exec_module(module)

    class Gate(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name != "service.app":
                return None
            spec = importlib.machinery.PathFinder.find_spec(name, path)
            spec.loader = Gated(spec.loader)
            return spec

    sys.meta_path.insert(0, Gate())
    from clare_cli import app
    app(["serve", "--no-worker", "--port", sys.argv[2]])
    """
)


def _get(port: int, path: str) -> httpx.Response | None:
    try:
        return httpx.get(f"http://127.0.0.1:{port}{path}", timeout=2)
    except httpx.HTTPError:
        return None


def test_serve_answers_healthz_before_the_api_is_imported(settings: Settings, tmp_path: Path) -> None:
    port, gate, log = _free_port(), tmp_path / "gate", tmp_path / "serve.log"
    command = [sys.executable, "-c", GATED_SERVE, str(gate), str(port)]
    serve = subprocess.Popen(
        command,
        env=worker_env(settings),
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        healthz = wait_for(lambda: _get(port, "/healthz"), 60, "/healthz to answer", log)
        assert healthz.status_code == 200 and healthz.json() == {"status": "ok"}
        readyz = _get(port, "/readyz")
        assert readyz is not None and readyz.status_code == 503
        assert (
            readyz.json()["error"]["code"] == "not_ready" and "starting" in readyz.json()["error"]["message"]
        )
        policies = _get(port, "/v1/policies")
        assert policies is not None and policies.status_code == 503 and policies.headers["retry-after"]
        gate.touch()
        wait_for(lambda: _built(port), 120, "the API to be built", log)  # a key is asked for: the real app
        readyz = _get(port, "/readyz")  # the real readiness (no worker runs here), no longer "starting"
        assert readyz is not None and "starting" not in readyz.text
    finally:
        os.killpg(serve.pid, signal.SIGTERM)
        try:
            serve.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(serve.pid, signal.SIGKILL)
            serve.wait()


async def _lifespan(app: StartingApp) -> tuple[asyncio.Queue, asyncio.Queue, asyncio.Task]:
    receive: asyncio.Queue = asyncio.Queue()
    send: asyncio.Queue = asyncio.Queue()
    task = asyncio.create_task(app({"type": "lifespan"}, receive.get, send.put))
    await receive.put({"type": "lifespan.startup"})
    assert (await asyncio.wait_for(send.get(), 10))["type"] == "lifespan.startup.complete"
    return receive, send, task


def test_the_real_app_serves_with_its_lifespan_once_built(settings: Settings) -> None:
    from service.app import create_app

    release = threading.Event()
    built = []

    def build() -> object:
        assert release.wait(30)
        built.append(create_app(settings))
        return built[0]

    async def scenario() -> None:
        shell = StartingApp(build)
        receive, send, task = await _lifespan(shell)
        transport = httpx.ASGITransport(app=shell)
        async with httpx.AsyncClient(transport=transport, base_url="http://localhost") as client:
            assert (await client.get("/healthz")).status_code == 200
            assert (await client.get("/readyz")).status_code == 503
            release.set()
            for _ in range(300):
                if (await client.get("/readyz")).status_code == 200:
                    break
                await asyncio.sleep(0.1)
            assert (await client.get("/readyz")).json()["status"] == "ready"
            assert (await client.get("/v1/policies")).status_code == 401
        refresher = built[0].state.refresher
        assert refresher._thread is not None and refresher._thread.is_alive()  # its lifespan ran
        await receive.put({"type": "lifespan.shutdown"})
        assert (await asyncio.wait_for(send.get(), 30))["type"] == "lifespan.shutdown.complete"
        await task
        assert refresher._thread is None  # stopped on shutdown

    asyncio.run(scenario())


def test_a_build_that_fails_stops_the_server(monkeypatch: pytest.MonkeyPatch) -> None:
    raised: list[int] = []
    monkeypatch.setattr(signal, "raise_signal", raised.append)

    def build() -> object:
        raise RuntimeError("registry migration failed")

    async def scenario() -> None:
        shell = StartingApp(build)
        receive, send, task = await _lifespan(shell)
        for _ in range(100):
            if raised:
                break
            await asyncio.sleep(0.05)
        await receive.put({"type": "lifespan.shutdown"})
        await asyncio.wait_for(task, 10)

    asyncio.run(scenario())
    assert raised == [signal.SIGTERM]
