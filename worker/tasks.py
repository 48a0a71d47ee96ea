"""Celery tasks. Each task body is a thin shell over a function that can be called without Celery."""

from __future__ import annotations

import logging
import os
import socket
from typing import Any

from celery.signals import worker_init, worker_process_init, worker_ready, worker_shutdown
from celery.worker import state as worker_state
from sqlalchemy.exc import SQLAlchemyError

from service.core.config import get_settings
from service.jobs.evaluations import EvaluationError
from service.jobs.queue import EVALUATE_TASK, PRETRAIN_TASK, RUN_STAGE_TASK
from service.registry.jobs import JobKind
from service.registry.session import session_factory
from service.store import make_store
from worker.app import app
from worker.evaluation import run_evaluation_job
from worker.heartbeat import Heartbeat, broker_reachable
from worker.pipeline import run_stage_job
from worker.pretraining import run_pretraining_job
from worker.recovery import drop_finished_strays, orphaned_jobs, pending_stages
from worker.sweep import Sweeper, SweepThread

log = logging.getLogger("clare.worker.tasks")


@app.task(name="clare.ping")
def ping() -> dict[str, str | int]:
    """Liveness probe: proves a worker is consuming this broker, and which one."""
    return {"host": socket.gethostname(), "pid": os.getpid()}


@app.task(name=RUN_STAGE_TASK)
def run_stage(stage_id: int) -> dict[str, Any]:
    """Train the stage's policy up to date. A policy another worker holds is that worker's to train (it
    trains every stage queued behind its own), so this job ends at once instead of waiting on the broker
    with a delayed retry, which a broker outage turns into a dead worker."""
    outcome = run_stage_job(stage_id, get_settings())
    return {
        "stage_id": stage_id,
        "finished": {str(k): v for k, v in outcome.finished.items()},
        "busy": outcome.busy,
    }


@app.task(name=EVALUATE_TASK)
def evaluate(job_id: int) -> dict[str, Any]:
    """Rollouts of one version on its learned tasks; a job that cannot run fails with the reason (on
    its row), and is not retried."""
    try:
        rates = run_evaluation_job(job_id, get_settings())
    except EvaluationError as error:
        log.error("evaluation job %s rejected: %s", job_id, error.message)
        return {"job_id": job_id, "error": {"code": error.code, "message": error.message}}
    return {
        "job_id": job_id,
        "success_rates": None if rates is None else {str(k): v for k, v in rates.items()},
    }


@app.task(name=PRETRAIN_TASK)
def pretrain(job_id: int) -> dict[str, Any]:
    """Train a pre-training job's base and create its policy; a failure is recorded on the job."""
    return {"job_id": job_id, "policy": run_pretraining_job(job_id, get_settings())}


@worker_init.connect
@worker_process_init.connect
def _logging(**_: Any) -> None:
    """Celery's root handler prints clare's records; only their level comes from the settings."""
    logging.getLogger("clare").setLevel(get_settings().log_level)


@worker_ready.connect
def recover(**_: Any) -> list[int]:
    """Re-send the registry's pending stages: messages a killed worker held may be gone with it."""
    try:
        stage_ids = pending_stages(get_settings())
    except SQLAlchemyError as error:  # no registry yet: nothing can be pending
        log.warning("start-up sweep skipped: %s", error)
        return []
    for stage_id in stage_ids:
        run_stage.apply_async(args=[stage_id])
    if stage_ids:
        log.info("start-up sweep re-sent stages %s", stage_ids)
    for kind, job_id in orphaned_jobs(get_settings()):
        send_job(kind, job_id)
        log.info("start-up sweep re-sent %s job %s", kind, job_id)
    if cleaned := drop_finished_strays(get_settings(), make_store(get_settings())):
        log.info("start-up sweep deleted the last checkpoints of finished stages %s", cleaned)
    return stage_ids


def send_job(kind: JobKind, job_id: int) -> None:
    """Put job ``job_id`` of ``kind`` on the broker again."""
    (evaluate if kind == JobKind.EVALUATION else pretrain).apply_async(args=[job_id])


_sweeps: list[SweepThread] = []


def _idle() -> bool:
    """True while this worker runs and holds no task (the main process's own bookkeeping)."""
    return not worker_state.active_requests and not worker_state.reserved_requests


@worker_ready.connect
def start_sweep(**_: Any) -> None:
    """Every running worker keeps looking for stranded stages, not only when it starts."""
    settings = get_settings()
    sweeper = Sweeper(
        session_factory(settings.database_url),
        send_stage=lambda stage_id: run_stage.apply_async(args=[stage_id]),
        send_job=send_job,
        idle=_idle,
        resend_after_s=max(settings.stage_lease_s, 2 * settings.stage_sweep_s),
    )
    _sweeps.append(SweepThread(sweeper, settings.stage_sweep_s).start())


@worker_shutdown.connect
def stop_sweep(**_: Any) -> None:
    while _sweeps:
        _sweeps.pop().stop()


_heartbeats: list[Heartbeat] = []


@worker_ready.connect
def start_heartbeat(sender: Any = None, **_: Any) -> None:
    """The registry hears from this worker every few seconds (/readyz reads it); ``sender`` is the
    worker's consumer, whose node name, queues and broker connection the heartbeat reports."""
    settings = get_settings()
    heartbeat = Heartbeat(
        session_factory(settings.database_url),
        sender.hostname,
        list(sender.app.amqp.queues.consume_from),
        settings.worker_heartbeat_s,
        connected=lambda: broker_reachable(sender),
    )
    _heartbeats.append(heartbeat.start())


@worker_shutdown.connect
def stop_heartbeat(**_: Any) -> None:
    while _heartbeats:
        _heartbeats.pop().stop()
