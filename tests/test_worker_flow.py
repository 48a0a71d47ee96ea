"""End to end with a real worker process: stages taught through the HTTP API, acted on while they
train, learned in order, surviving a SIGKILLed worker; on the embedded SQLite broker and on Redis
with PostgreSQL."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from clare_client.protocol import Role
from service.app import create_app
from service.core.config import Settings
from service.jobs.queue import CeleryQueue
from service.registry.keys import create_api_key
from service.registry.models import Stage
from service.registry.session import session_scope
from tests.test_service_support import Api
from tests.test_worker_support import (
    act,
    check_registry_matches_checkpoints,
    stage_row,
    start_worker,
    stop_worker,
    submit_stage,
    upload_task,
    wait_for,
    worker_env,
)

STAGE_TIMEOUT_S = 150
LONG_STAGE_STEPS = 800  # a few seconds of training: long enough to act (and to kill) mid-stage


def _celery_api(settings: Settings) -> Iterator[Api]:
    """The app handing stages to Celery, as `clare serve` runs it."""
    queue = CeleryQueue(settings)
    app = create_app(settings, queue=queue)
    api = Api(TestClient(app, base_url="http://localhost"), app, settings, queue)  # type: ignore[arg-type]
    with session_scope(settings.database_url) as session:
        for role in Role:
            api.keys[role.value] = create_api_key(session, role, f"test-{role.value}")[1]
    with api.client:
        yield api


@pytest.fixture(
    params=[
        "embedded",
        pytest.param("redis+postgres", marks=[pytest.mark.redis, pytest.mark.postgres]),
    ]
)
def flow_settings(request: pytest.FixtureRequest, settings: Settings) -> Settings:
    changes: dict[str, object] = {"stage_lease_s": 4.0, "serving_refresh_s": 0.2, "stage_checkpoint_s": 0.5}
    if request.param == "redis+postgres":
        redis_url = request.getfixturevalue("redis_url")
        changes.update(
            database_url=request.getfixturevalue("postgres_url"),
            broker_url=redis_url,
            result_backend=redis_url,
        )
    return settings.model_copy(update=changes)


def _ready(api: Api, n: int, log: Path) -> dict:
    def check() -> dict | None:
        row = stage_row(api, "arm", n)
        assert row["status"] in ("queued", "running", "ready"), (row["status"], row["error"])
        return row if row["status"] == "ready" else None

    return wait_for(check, STAGE_TIMEOUT_S, f"stage {n} to be ready", log)


def _training(api: Api, n: int, log: Path) -> dict:
    return wait_for(
        lambda: (p := stage_row(api, "arm", n)["progress"])["phase"] == "adapters" and p["step"] > 0 and p,
        STAGE_TIMEOUT_S,
        f"stage {n} to train",
        log,
    )


def _resumable(api: Api) -> bool:
    with session_scope(api.settings.database_url) as session:
        return session.scalars(select(Stage.resume_artifact).where(Stage.index == 1)).one() is not None


@pytest.mark.celery
@pytest.mark.slow
def test_three_stages_through_the_api_with_a_worker_process(flow_settings: Settings, tmp_path: Path) -> None:
    log = tmp_path / "worker.log"
    for api in _celery_api(flow_settings):
        api.create_policy("arm")
        datasets = [upload_task(api, "arm", f"task {i}", i, tmp_path / f"d{i}") for i in range(3)]
        worker = start_worker(worker_env(flow_settings), log)
        try:
            assert act(api, "arm")["model_version"] == 0  # loaded before training starts
            submit_stage(api, "arm", datasets[0], adapter_steps=LONG_STAGE_STEPS)
            _training(api, 1, log)
            # While stage 1 trains, act is answered by version 0 ...
            assert {act(api, "arm")["model_version"] for _ in range(3)} == {0}
            assert stage_row(api, "arm", 1)["status"] == "running"
            _ready(api, 1, log)
            # ... and once it is ready, by version 1 (the API polls the registry and swaps it in).
            wait_for(lambda api=api: act(api, "arm")["model_version"] == 1, 30, "version 1 to be served", log)

            # Two stages submitted at once are learned one after the other, in order.
            submit_stage(api, "arm", datasets[1])
            submit_stage(api, "arm", datasets[2])
            second, third = _ready(api, 2, log), _ready(api, 3, log)
            assert second["finished_at"] <= third["started_at"]
            wait_for(lambda api=api: act(api, "arm")["model_version"] == 3, 30, "version 3 to be served", log)
        finally:
            stop_worker(worker)
        assert check_registry_matches_checkpoints(flow_settings, api.store, "arm") == 3
        assert [row["timings"]["attempt"] for row in (second, third)] == [1, 1]


@pytest.mark.celery
@pytest.mark.slow
def test_a_worker_killed_mid_stage_is_replaced_and_the_stage_completes_once(
    flow_settings: Settings, tmp_path: Path
) -> None:
    settings = flow_settings
    log = tmp_path / "worker.log"
    for api in _celery_api(settings):
        api.create_policy("arm")
        submit_stage(
            api, "arm", upload_task(api, "arm", "task 0", 0, tmp_path / "d0"), adapter_steps=LONG_STAGE_STEPS
        )
        worker = start_worker(worker_env(settings), log)
        try:
            _training(api, 1, log)
            wait_for(lambda api=api: _resumable(api), STAGE_TIMEOUT_S, "a training checkpoint", log)
        finally:
            stop_worker(worker, signal.SIGKILL)
        # The dead worker published nothing; the base keeps serving.
        row = stage_row(api, "arm", 1)
        assert row["status"] == "running" and row["artifact_key"] is None
        assert act(api, "arm")["model_version"] == 0

        # Its message died with it (the SQLite transport held it in memory; Redis would hold it back for
        # the visibility timeout): the new worker's start-up sweep finds the stage, waits out the dead
        # worker's lease, reloads version 0 and resumes training from the newest checkpoint.
        worker = start_worker(worker_env(settings), log)
        try:
            row = _ready(api, 1, log)
        finally:
            stop_worker(worker)
        # It resumed from the training checkpoint the dead worker saved, not from step 1.
        assert row["timings"]["attempt"] == 2 and row["timings"]["resumed_after_step"] > 0
        assert check_registry_matches_checkpoints(settings, api.store, "arm") == 1
        wait_for(lambda api=api: act(api, "arm")["model_version"] == 1, 30, "version 1 to be served", log)
