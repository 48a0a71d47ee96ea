"""How the API hands work to the workers: "look at stage N" or "run job N", a message naming a row
the registry holds. The row (status queued) is the source of truth; the message only says "now", so a
duplicated or lost one costs a no-op or a wait for the sweep (worker.sweep).

``CeleryQueue`` sends the messages to a deployment's workers on the broker the settings name; only
the broker is needed to send, so the API builds a bare Celery client here instead of importing the
worker package, and the task names and their queues are the contract between the two. Each kind of
job has a queue of its own, so a deployment can give stage training and pre-training to GPU machines
and evaluations (simulator rollouts, CPU-bound) to CPU machines: ``clare worker --queues ...``.
``InProcessQueue`` keeps them in memory: the API without a worker (tests, read-only replicas).
"""

from __future__ import annotations

import threading
from typing import Protocol

from celery import Celery

from service.core.config import Settings
from service.registry.jobs import JobKind

RUN_STAGE_TASK = "clare.run_stage"
EVALUATE_TASK = "clare.evaluate"
PRETRAIN_TASK = "clare.pretrain"
# The task that runs each kind of job of the ``jobs`` table.
JOB_TASKS = {JobKind.EVALUATION: EVALUATE_TASK, JobKind.PRETRAINING: PRETRAIN_TASK}
STAGES_QUEUE = "stages"
EVALUATIONS_QUEUE = "evaluations"
PRETRAINING_QUEUE = "pretraining"
# The queue each task goes to; a worker consumes the queues it is started with (all by default).
TASK_QUEUES = {
    RUN_STAGE_TASK: STAGES_QUEUE,
    EVALUATE_TASK: EVALUATIONS_QUEUE,
    PRETRAIN_TASK: PRETRAINING_QUEUE,
}
JOB_QUEUES = (STAGES_QUEUE, EVALUATIONS_QUEUE, PRETRAINING_QUEUE)
# An unreachable broker fails the request (503) within seconds instead of hanging it.
RETRY_POLICY = {"max_retries": 2, "interval_start": 0.2, "interval_step": 0.5, "interval_max": 1.0}


class JobQueue(Protocol):
    # Whether workers consume what this queue sends (so /readyz checks their heartbeats).
    workers_expected: bool

    def send_stage(self, stage_id: int) -> None:
        """Ask a worker to train the queued stage ``stage_id``; raise if the hand-off failed."""
        ...

    def send_job(self, kind: JobKind, job_id: int) -> None:
        """Ask a worker to run the queued job ``job_id`` of ``kind``; raise if the hand-off failed."""
        ...


class InProcessQueue:
    """Collects what was sent, in memory."""

    workers_expected = False

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._stages: list[int] = []
        self.jobs: list[tuple[JobKind, int]] = []

    def send_stage(self, stage_id: int) -> None:
        with self._lock:
            self._stages.append(stage_id)

    def send_job(self, kind: JobKind, job_id: int) -> None:
        with self._lock:
            self.jobs.append((kind, job_id))

    def drain(self) -> list[int]:
        """The stage ids sent since the last drain, in order."""
        with self._lock:
            sent, self._stages = self._stages, []
        return sent


class CeleryQueue:
    """Sends ``clare.run_stage(stage_id)``, ``clare.evaluate(job_id)`` and ``clare.pretrain(job_id)``
    to the workers, each on its queue (``TASK_QUEUES``)."""

    workers_expected = True

    def __init__(self, settings: Settings) -> None:
        settings.ensure_dirs()
        self.client = Celery("clare-api", broker=settings.broker_url)
        self.client.conf.update(task_serializer="json", accept_content=["json"], task_ignore_result=True)

    def send_stage(self, stage_id: int) -> None:
        self._send(RUN_STAGE_TASK, stage_id)

    def send_job(self, kind: JobKind, job_id: int) -> None:
        self._send(JOB_TASKS[kind], job_id)

    def _send(self, task: str, row_id: int) -> None:
        self.client.send_task(
            task, args=[row_id], queue=TASK_QUEUES[task], ignore_result=True, retry_policy=RETRY_POLICY
        )
