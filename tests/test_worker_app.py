"""A real Celery worker process consumes the embedded SQLite broker and, in CI, Redis."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.core.config import Settings
from worker.app import make_celery


def _start_worker(env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "celery", "-A", "worker.app", "worker", "--pool=solo", "--loglevel=INFO"],
        env=env,
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


@pytest.fixture
def worker_env(tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLARE_") or k.startswith("CLARE_TEST_")}
    env["CLARE_DATA_DIR"] = str(tmp_path / "clare")
    return env


def _ping_through(env: dict[str, str], tmp_path: Path) -> Iterator[dict]:
    settings = Settings(
        data_dir=Path(env["CLARE_DATA_DIR"]),
        broker_url=env.get("CLARE_BROKER_URL", ""),
        result_backend=env.get("CLARE_RESULT_BACKEND", ""),
    )
    client = make_celery(settings)
    process = _start_worker(env, tmp_path / "worker.log")
    try:
        result = client.send_task("clare.ping").get(timeout=90)
        yield result
    finally:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait(timeout=30)


@pytest.mark.celery
@pytest.mark.slow
def test_embedded_worker_answers_over_the_sqlite_broker(worker_env: dict[str, str], tmp_path: Path) -> None:
    for result in _ping_through(worker_env, tmp_path):
        assert result["pid"] != os.getpid()
        assert isinstance(result["host"], str)
    assert (tmp_path / "clare" / "broker.db").exists()


@pytest.mark.celery
@pytest.mark.redis
@pytest.mark.slow
def test_worker_answers_over_redis(worker_env: dict[str, str], redis_url: str, tmp_path: Path) -> None:
    worker_env["CLARE_BROKER_URL"] = redis_url
    worker_env["CLARE_RESULT_BACKEND"] = redis_url
    for result in _ping_through(worker_env, tmp_path):
        assert result["pid"] != os.getpid()
    assert not (tmp_path / "clare" / "broker.db").exists()


def test_stage_jobs_survive_a_lost_worker_by_configuration(tmp_path: Path) -> None:
    embedded = make_celery(Settings(data_dir=tmp_path))
    assert embedded.conf.task_acks_late and embedded.conf.task_reject_on_worker_lost
    assert embedded.conf.worker_prefetch_multiplier == 1
    assert "visibility_timeout" not in (embedded.conf.broker_transport_options or {})

    production = make_celery(Settings(data_dir=tmp_path, broker_url="redis://127.0.0.1:6379/0"))
    assert production.conf.broker_transport_options["visibility_timeout"] >= 6 * 3600


def test_an_unreachable_broker_fails_the_hand_off_fast_and_leaves_no_stage(
    settings: Settings, tmp_path: Path
) -> None:
    import time

    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.jobs.queue import CeleryQueue
    from service.registry.models import Stage
    from service.registry.session import session_scope
    from tests.test_service_support import STATE_SCHEMA, TINY, episodes, hdf5_file

    dead = settings.model_copy(update={"broker_url": "redis://127.0.0.1:1/0", "dev_no_auth": True})
    with TestClient(create_app(dead, queue=CeleryQueue(dead)), base_url="http://localhost") as client:
        body = {"name": "arm", "feature_schema": STATE_SCHEMA.to_dict(), "preset": "tiny", "overrides": TINY}
        assert client.post("/v1/policies", json=body).status_code == 201
        with hdf5_file(episodes(STATE_SCHEMA), tmp_path).open("rb") as handle:
            dataset = client.post("/v1/policies/arm/datasets", files={"file": ("d.hdf5", handle)}).json()
        began = time.monotonic()
        response = client.post("/v1/policies/arm/stages", json={"dataset_id": dataset["id"]})
        assert time.monotonic() - began < 15
    assert response.status_code == 503 and response.json()["error"]["code"] == "queue_unavailable"
    with session_scope(dead.database_url) as session:
        assert session.query(Stage).count() == 0
