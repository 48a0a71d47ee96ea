"""Workers by capability: each kind of job on its own Celery queue, ``clare worker --queues`` consuming
only the ones named, and ``--device`` / ``CLARE_WORKER_DEVICE`` choosing where a worker trains."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from typer.testing import CliRunner

from clare_cli import app as cli
from clare_cli.worker import celery_arguments, parse_queues
from service.core.config import Settings
from service.jobs.queue import (
    EVALUATE_TASK,
    JOB_QUEUES,
    PRETRAIN_TASK,
    RUN_STAGE_TASK,
    TASK_QUEUES,
    CeleryQueue,
)
from service.registry.jobs import JobKind
from tests.test_worker_support import stop_worker, wait_for, worker_env
from worker.app import make_celery
from worker.device import DeviceUnavailable, resolve_device


def test_each_kind_of_job_is_sent_to_its_own_queue(
    settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    queue = CeleryQueue(settings)
    sent: list[tuple[str, list[int], str]] = []
    monkeypatch.setattr(
        queue.client,
        "send_task",
        lambda name, **options: sent.append((name, options["args"], options["queue"])),
    )
    queue.send_stage(7)
    queue.send_job(JobKind.EVALUATION, 1)
    queue.send_job(JobKind.PRETRAINING, 3)
    assert sent == [
        (RUN_STAGE_TASK, [7], "stages"),
        (EVALUATE_TASK, [1], "evaluations"),
        (PRETRAIN_TASK, [3], "pretraining"),
    ]
    assert set(TASK_QUEUES.values()) == set(JOB_QUEUES)


def test_the_worker_app_routes_its_own_sends_and_consumes_every_queue_by_default(tmp_path: Path) -> None:
    app = make_celery(Settings(data_dir=tmp_path))
    # The start-up sweep re-sends stages and pre-training jobs from the worker: the same queues.
    for task, queue in TASK_QUEUES.items():
        assert app.amqp.router.route({}, task)["queue"].name == queue
    # A worker without --queues (the embedded one, `celery -A worker.app worker`) takes every job.
    assert {queue.name for queue in app.conf.task_queues} >= set(JOB_QUEUES)


def test_worker_queues_are_checked_and_passed_to_celery() -> None:
    assert parse_queues("stages, pretraining") == ["stages", "pretraining"]
    for wrong in ("stage", "stages,gpu", " , "):
        with pytest.raises(Exception, match="name one or more of stages, evaluations, pretraining"):
            parse_queues(wrong)
    assert "--queues=evaluations" in celery_arguments(1, "INFO", ["evaluations"], "cpu@%h")
    assert "--hostname=cpu@%h" in celery_arguments(1, "INFO", ["evaluations"], "cpu@%h")
    assert not any(a.startswith(("--queues", "--hostname")) for a in celery_arguments(1, "INFO", None, None))


def test_auto_takes_the_gpu_when_there_is_one(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(DeviceUnavailable, match="no CUDA device"):
        resolve_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert resolve_device("auto") == torch.device("cuda")
    assert resolve_device("cuda:0") == torch.device("cuda", 0)
    with pytest.raises(DeviceUnavailable, match="has 1 CUDA device"):
        resolve_device("cuda:1")


def test_clare_worker_refuses_a_device_or_queue_it_cannot_serve(
    settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    runner = CliRunner()
    missing = runner.invoke(cli, ["worker", "--device", "cuda"])
    assert missing.exit_code == 2 and "no CUDA device" in missing.output
    unknown = runner.invoke(cli, ["worker", "--device", "tpu"])
    assert unknown.exit_code == 2 and "worker_device" in unknown.output
    typo = runner.invoke(cli, ["worker", "--queues", "stage"])
    assert typo.exit_code == 2 and "name one or more of" in typo.output


def test_a_stage_trains_on_the_configured_device(
    settings: Settings, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without a GPU here, the check is that the model is moved to what the setting resolves to."""
    from clare.continual import ClarePolicy
    from tests.test_service_support import make_api
    from tests.test_worker_support import stage_row, submit_stage, upload_task
    from worker import pipeline

    asked: list[str] = []
    moved: list[Any] = []
    real_to = ClarePolicy.to

    def resolve(name: str) -> torch.device:
        asked.append(name)
        return torch.device("cpu")

    def to(self: ClarePolicy, *args: Any, **kwargs: Any) -> ClarePolicy:
        moved.append(args[0] if args else kwargs.get("device"))
        return real_to(self, *args, **kwargs)

    monkeypatch.setattr(pipeline, "resolve_device", resolve)
    monkeypatch.setattr(ClarePolicy, "to", to)
    chosen = settings.model_copy(update={"worker_device": "cuda:3"})
    for api in make_api(chosen):
        api.create_policy("arm")
        submit_stage(api, "arm", upload_task(api, "arm", "task 0", 0, tmp_path / "d"))
        assert pipeline.run_stage_job(1, chosen, store=api.store).finished == {1: "ready"}
        assert asked == ["cuda:3"] and moved == [torch.device("cpu")]
        assert stage_row(api, "arm", 1)["timings"]["device"] == "cpu"


@pytest.mark.celery
@pytest.mark.redis
@pytest.mark.slow
def test_a_worker_consumes_only_the_queues_it_is_given(
    settings: Settings, redis_url: str, tmp_path: Path
) -> None:
    import redis

    from service.registry import migrate

    routed = settings.model_copy(update={"broker_url": redis_url, "result_backend": redis_url})
    migrate.upgrade(routed.database_url)
    log = tmp_path / "worker.log"
    command = [sys.executable, "-c", "from clare_cli import app; app()", "worker", "--queues", "evaluations"]
    command += ["--hostname", f"evaluations-{os.getpid()}@%h"]
    process = subprocess.Popen(
        command,
        env=worker_env(routed),
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    broker = redis.Redis.from_url(redis_url)
    queue = CeleryQueue(routed)
    stage_id = 10_000_000 + os.getpid()  # no such stage or job: nothing may ever run it
    try:
        control = make_celery(routed).control
        wait_for(
            lambda: control.ping(destination=[f"evaluations-{os.getpid()}@{socket.gethostname()}"]),
            90,
            "the worker to answer",
            log,
        )
        queue.send_stage(stage_id)
        queue.send_job(JobKind.EVALUATION, stage_id)
        # Run to the end (it finds no such job), so stopping the worker gives nothing back.
        done = re.compile(r"Task clare\.evaluate\[[0-9a-f-]+\] (succeeded|failed|raised)")
        wait_for(lambda: done.search(log.read_text()), 120, "the evaluation to run", log)
        assert "Task clare.run_stage[" not in log.read_text()
        assert any(_ours(message, stage_id) for message in broker.lrange("stages", 0, -1))
    finally:
        stop_worker(process)
        # Leave the shared broker as it was: the next test's workers must not find these messages.
        for name in ("stages", "evaluations"):
            for message in broker.lrange(name, 0, -1):
                if _ours(message, stage_id):
                    broker.lrem(name, 1, message)


def _ours(message: bytes, marker: int) -> bool:
    """Whether a Celery message, as kombu's Redis transport stores it, carries ``marker`` as its
    positional argument."""
    import base64

    args, _, _ = json.loads(base64.b64decode(json.loads(message)["body"]))
    return args == [marker]
