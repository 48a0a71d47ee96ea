"""Faults on the production layout: PostgreSQL, a Redis broker and two real worker processes, none of
them restarted by the test. A SIGKILLed training worker's stage is finished by the other worker; a
stage whose broker message Redis lost on a restart still runs; a one-minute PostgreSQL outage mid-stage
never makes act answer 500, and the stage finishes by itself. Each ends with no lost, duplicated or
orphaned stage, adapter or blob. An 8 s Redis outage while one worker trains and the other has just
found that policy busy kills neither worker, and trains each stage once."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from celery import Celery
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.engine import make_url

from clare_client.protocol import Role
from service.app import create_app
from service.core.config import Settings
from service.jobs.queue import CeleryQueue
from service.registry.keys import create_api_key
from service.registry.models import Lease, Policy, Stage
from service.registry.session import session_scope
from tests.servers import REDIS_SERVER, TcpProxy, orphaned_blobs, private_redis
from tests.test_service_support import Api
from tests.test_worker_support import (
    check_registry_matches_checkpoints,
    start_worker,
    stop_worker,
    submit_stage,
    upload_task,
    wait_for,
    worker_env,
)

pytestmark = [pytest.mark.celery, pytest.mark.postgres, pytest.mark.redis, pytest.mark.slow]

TIMEOUT_S = 300
LONG_STEPS = 800  # long enough to be killed, or cut off, mid-stage
BUSY_STEPS = 4 * LONG_STEPS  # keeps both workers busy however fast the machine trains
OUTAGE_S = 60
BROKER_OUTAGE_S = 8
BUSY_LOG = "is being trained by another worker"
WORKER_SETTINGS = {"CLARE_STAGE_SWEEP_S": "1", "CLARE_REGISTRY_RETRY_S": "240", "CLARE_LOG_LEVEL": "INFO"}
STATE = [0.1, -0.2, 0.3, 0.0]


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Any]:
    from tests.conftest import require

    require(REDIS_SERVER is not None, "redis-server is not installed")
    with private_redis(tmp_path / "redis") as redis:
        yield redis


def _settings(settings: Settings, database_url: str, broker_url: str) -> Settings:
    return settings.model_copy(
        update={
            "database_url": database_url,
            "broker_url": broker_url,
            "result_backend": broker_url,
            "stage_lease_s": 4.0,
            "stage_checkpoint_s": 0.5,
            "serving_refresh_s": 0.2,
            "stage_sweep_s": 1.0,
        }
    )


@contextmanager
def _api(settings: Settings) -> Iterator[Api]:
    app = create_app(settings, queue=CeleryQueue(settings))
    api = Api(TestClient(app, base_url="http://localhost"), app, settings, None)  # type: ignore[arg-type]
    with session_scope(settings.database_url) as session:
        for role in Role:
            api.keys[role.value] = create_api_key(session, role, f"test-{role.value}")[1]
    with api.client:
        yield api


@contextmanager
def _workers(settings: Settings, directory: Path, count: int = 2) -> Iterator[list[subprocess.Popen[bytes]]]:
    env = worker_env(settings, **WORKER_SETTINGS)
    logs = [directory / f"worker-{i}.log" for i in range(count)]
    workers = [start_worker(env, log, name=f"worker-{i}@%h") for i, log in enumerate(logs)]
    try:
        # Ready (start-up sweep done) before the test submits anything: from then on only the periodic
        # sweep can find what a fault strands.
        wait_for(
            lambda: all(log.exists() and " ready." in log.read_text(errors="replace") for log in logs),
            120,
            "the workers to be ready",
        )
        yield workers
    finally:
        for worker in workers:
            stop_worker(worker, signal.SIGKILL)


def _logs(directory: Path) -> Path:
    combined = directory / "workers.log"
    combined.write_text(
        "".join(p.read_text(errors="replace")[-4000:] for p in sorted(directory.glob("worker-*.log")))
    )
    return combined


def _stage(settings: Settings, policy: str, n: int) -> Stage:
    with session_scope(settings.database_url) as session:
        row = session.scalars(select(Stage).join(Policy).where(Policy.name == policy, Stage.index == n)).one()
        session.expunge(row)
        return row


def _wait_status(settings: Settings, policy: str, n: int, status: str, directory: Path) -> Stage:
    def check() -> Stage | None:
        row = _stage(settings, policy, n)
        assert row.status in ("queued", "running", status), (row.status, row.error)
        return row if row.status == status else None

    return wait_for(check, TIMEOUT_S, f"{policy} stage {n} to be {status}", _logs(directory))


def _training(settings: Settings, policy: str, directory: Path) -> None:
    def check() -> bool:
        row = _stage(settings, policy, 1)
        return row.progress.get("phase") == "adapters" and row.resume_artifact is not None

    wait_for(check, TIMEOUT_S, f"{policy} to train with a checkpoint", _logs(directory))


def _check_no_duplicates_or_orphans(api: Api, policies: list[str]) -> None:
    settings = api.settings
    with session_scope(settings.database_url) as session:
        assert session.scalar(select(func.count()).select_from(Stage)) == len(policies)
    for policy in policies:
        assert check_registry_matches_checkpoints(settings, api.store, policy) == 1
    assert orphaned_blobs(settings, api.store) == set()
    assert not list(settings.scratch_dir.glob("stage-*"))


def _start(api: Api, policy: str, directory: Path, steps: int = LONG_STEPS) -> None:
    api.create_policy(policy)
    dataset = upload_task(api, policy, f"task {policy}", len(policy), directory / policy)
    submit_stage(api, policy, dataset, adapter_steps=steps)


def test_a_sigkilled_training_worker_s_stage_is_finished_by_the_other_one_once(
    settings: Settings, postgres_url: str, broker: Any, tmp_path: Path
) -> None:
    settings = _settings(settings, postgres_url, broker.url)
    with _api(settings) as api, _workers(settings, tmp_path) as workers:
        _start(api, "arm", tmp_path)
        _training(settings, "arm", tmp_path)
        with session_scope(settings.database_url) as session:
            owner = session.scalars(select(Lease.owner).where(Lease.name.startswith("policy:"))).one()
        trainer = next(w for w in workers if f":{w.pid}:" in owner)
        os.killpg(trainer.pid, signal.SIGKILL)
        trainer.wait()
        row = _wait_status(settings, "arm", 1, "ready", tmp_path)
        survivor = next(w for w in workers if w is not trainer)
        assert survivor.poll() is None  # nobody restarted anything
        assert row.attempts == 2 and row.timings["resumed_after_step"] > 0
        _check_no_duplicates_or_orphans(api, ["arm"])


def test_a_stage_whose_message_redis_lost_on_a_restart_still_runs(
    settings: Settings, postgres_url: str, broker: Any, tmp_path: Path
) -> None:
    settings = _settings(settings, postgres_url, broker.url)
    with _api(settings) as api, _workers(settings, tmp_path):
        for policy in ("busy-a", "busy-b"):
            _start(api, policy, tmp_path, steps=BUSY_STEPS)
        for policy in ("busy-a", "busy-b"):
            _wait_status(settings, policy, 1, "running", tmp_path)
        _start(api, "waiting", tmp_path, steps=12)  # both workers are busy: its message waits in Redis
        time.sleep(1.0)
        # The premise: neither busy stage finished meanwhile (on a fast machine one could, and the
        # waiting stage would simply run), so the message really is waiting when Redis goes down.
        assert [_stage(settings, p, 1).status for p in ("busy-a", "busy-b")] == ["running", "running"]
        assert _stage(settings, "waiting", 1).status == "queued"
        broker.restart()  # no persistence: the waiting message is gone
        for policy in ("busy-a", "busy-b", "waiting"):
            row = _wait_status(settings, policy, 1, "ready", tmp_path)
            assert row.attempts == 1, policy
        _check_no_duplicates_or_orphans(api, ["busy-a", "busy-b", "waiting"])


def test_a_one_minute_postgres_outage_mid_stage_never_makes_act_500_and_the_stage_finishes(
    settings: Settings, postgres_url: str, broker: Any, tmp_path: Path
) -> None:
    direct = make_url(postgres_url)
    proxy = TcpProxy(direct.host or "127.0.0.1", direct.port or 5432)
    through_proxy = direct.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
    settings = _settings(settings, through_proxy, broker.url)
    checks = settings.model_copy(update={"database_url": postgres_url})  # the test's own view, no outage
    body = {"observation": {"observation.state": STATE}, "task": "task arm", "seed": 1}
    try:
        with _api(settings) as api, _workers(settings, tmp_path):
            _start(api, "arm", tmp_path)
            _training(checks, "arm", tmp_path)
            before = api.request("POST", "/v1/policies/arm/act", role="robot", json=body)
            assert before.status_code == 200 and before.json()["model_version"] == 0
            proxy.cut()
            statuses: list[int] = []
            ended = time.monotonic() + OUTAGE_S
            while time.monotonic() < ended:
                response = api.request("POST", "/v1/policies/arm/act", role="robot", json=body)
                statuses.append(response.status_code)
                assert response.status_code in (200, 503), response.text
                if response.status_code == 200:
                    assert response.json()["model_version"] == 0
                time.sleep(0.5)
            proxy.restore()
            assert statuses.count(200) > len(statuses) // 2  # served from what the process holds
            _wait_status(checks, "arm", 1, "ready", tmp_path)
            wait_for(
                lambda: (
                    api.request("POST", "/v1/policies/arm/act", role="robot", json=body).json()[
                        "model_version"
                    ]
                    == 1
                ),
                60,
                "version 1 to be served",
            )
            _check_no_duplicates_or_orphans(api, ["arm"])
    finally:
        proxy.close()


def test_an_8_s_redis_outage_kills_neither_the_training_nor_the_waiting_worker(
    settings: Settings, postgres_url: str, broker: Any, tmp_path: Path
) -> None:
    """Stage 2 of a policy is queued while stage 1 trains on one worker; the other worker takes stage
    2's message, finds the policy busy, and must hold nothing (a delayed retry) that the outage turns
    into "Unrecoverable error" and an exit."""
    settings = _settings(settings, postgres_url, broker.url)
    with _api(settings) as api, _workers(settings, tmp_path) as workers:
        _start(api, "arm", tmp_path)
        _training(settings, "arm", tmp_path)
        second = upload_task(api, "arm", "task arm two", 7, tmp_path / "arm-2")
        submit_stage(api, "arm", second, adapter_steps=12)
        wait_for(lambda: BUSY_LOG in _logs(tmp_path).read_text(), TIMEOUT_S, "the busy policy to be seen")
        assert _stage(settings, "arm", 1).status == "running"  # the premise: the outage hits a stage
        broker.stop()
        time.sleep(BROKER_OUTAGE_S)
        broker.start()
        for n in (1, 2):
            row = _wait_status(settings, "arm", n, "ready", tmp_path)
            assert row.attempts == 1, n
        # Alive, and consuming the broker again: each answers a ping addressed to it.
        client = Celery(broker=broker.url)
        for i in range(2):
            name = f"worker-{i}@{socket.gethostname()}"
            replies = wait_for(
                lambda name=name: client.control.ping(destination=[name], timeout=2.0),
                60,
                f"{name} to answer a ping",
                _logs(tmp_path),
            )
            assert any(name in reply for reply in replies)
        assert [w.poll() for w in workers] == [None, None], _logs(tmp_path).read_text()
        text = "".join(p.read_text(errors="replace") for p in sorted(tmp_path.glob("worker-*.log")))
        assert "Unrecoverable error" not in text
        for stage_id in (_stage(settings, "arm", 1).id, _stage(settings, "arm", 2).id):
            assert text.count(f"stage {stage_id} ready:") == 1
        with session_scope(settings.database_url) as session:
            assert session.scalar(select(func.count()).select_from(Stage)) == 2
        assert check_registry_matches_checkpoints(settings, api.store, "arm") == 2
        assert orphaned_blobs(settings, api.store) == set()
