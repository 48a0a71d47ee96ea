"""Real worker processes and their heartbeats as /readyz reads them: live while running, disconnected
while its Redis is down (and live again after), dead once killed, not expected once stopped cleanly;
on the embedded SQLite broker too."""

from __future__ import annotations

import signal
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from service.core.config import Settings
from service.jobs.queue import JOB_QUEUES, CeleryQueue
from tests.servers import REDIS_SERVER, private_redis
from tests.test_service_support import Api, make_api
from tests.test_worker_support import start_worker, stop_worker, wait_for, worker_env

pytestmark = [pytest.mark.celery, pytest.mark.slow]

HEARTBEAT = {"CLARE_WORKER_HEARTBEAT_S": "0.5", "CLARE_LOG_LEVEL": "INFO"}
NAME = f"beat@{socket.gethostname()}"


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Any]:
    from tests.conftest import require

    require(REDIS_SERVER is not None, "redis-server is not installed")
    with private_redis(tmp_path / "redis") as redis:
        yield redis


@contextmanager
def _api(settings: Settings) -> Iterator[Api]:
    yield from make_api(settings, queue=CeleryQueue(settings))


def _readyz(api: Api) -> tuple[int, dict[str, Any]]:
    response = api.request("GET", "/readyz", role="viewer")
    return response.status_code, response.json()


def _state(api: Api) -> str | None:
    """This test's worker as /readyz reports it to a reader (None: not listed)."""
    status, body = _readyz(api)
    if status == 200:
        return next((w["state"] for w in body["workers"] if w["name"] == NAME), None)
    message = body["error"]["message"]
    for state in ("dead", "disconnected"):
        if f"worker {NAME} is {state}" in message:
            return state
    return None


@pytest.mark.redis
def test_a_worker_reads_live_disconnected_while_redis_is_down_live_again_then_dead(
    settings: Settings, broker: Any, tmp_path: Path
) -> None:
    settings = settings.model_copy(update={"broker_url": broker.url, "result_backend": broker.url})
    log = tmp_path / "worker.log"
    with _api(settings) as api:
        assert api.client.get("/readyz").status_code == 503  # no worker yet: nothing would train
        worker = start_worker(worker_env(settings, **HEARTBEAT), log, name="beat@%h")
        try:
            wait_for(lambda: _state(api) == "live", 120, "the worker's first heartbeat", log)
            status, body = _readyz(api)
            assert status == 200 and body["status"] == "ready"
            assert set(JOB_QUEUES) <= set(body["workers"][0]["queues"])
            assert api.client.get("/readyz").json() == {"status": "ready"}

            broker.stop()
            wait_for(lambda: _state(api) == "disconnected", 30, "the worker to read disconnected", log)
            assert api.client.get("/readyz").status_code == 503
            broker.start()
            wait_for(lambda: _state(api) == "live", 60, "the worker to read live again", log)
            assert worker.poll() is None

            stop_worker(worker, signal.SIGKILL)
            wait_for(lambda: _state(api) == "dead", 30, "the killed worker to read dead", log)
            assert api.client.get("/readyz").status_code == 503
        finally:
            stop_worker(worker, signal.SIGKILL)
        text = log.read_text()
        assert text.count("broker unreachable") == 1 and text.count("broker reachable again") == 1


def test_an_embedded_worker_beats_on_the_sqlite_broker_and_a_clean_stop_is_not_a_death(
    settings: Settings, tmp_path: Path
) -> None:
    log = tmp_path / "worker.log"
    with _api(settings) as api:
        worker = start_worker(worker_env(settings, **HEARTBEAT), log, name="beat@%h")
        try:
            wait_for(lambda: _state(api) == "live", 120, "the worker's first heartbeat", log)
            assert api.client.get("/readyz").json() == {"status": "ready"}
        finally:
            stop_worker(worker, signal.SIGTERM)
        assert _state(api) is None  # its row went with it: not expected, so not dead
        status, body = _readyz(api)
        assert status == 503 and "no live worker consumes" in body["error"]["message"]
