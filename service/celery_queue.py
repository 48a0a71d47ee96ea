"""The StageQueue of a deployment with workers: messages on the Celery broker the settings name.

Only the broker is needed to send, so the API builds a bare client here instead of importing the
worker package; the task names and their queues are the contract between the two. Each kind of job
has a queue of its own, so a deployment can give stage training and pre-training to GPU machines
and evaluations (simulator rollouts, CPU-bound) to CPU machines: ``clare worker --queues ...``.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from celery import Celery

from service.core.config import Settings
from service.jobs import EvaluationRequest

RUN_STAGE_TASK = "clare.run_stage"
EVALUATE_TASK = "clare.evaluate"
PRETRAIN_TASK = "clare.pretrain"
STAGES_QUEUE = "stages"
EVALUATIONS_QUEUE = "evaluations"
PRETRAINING_QUEUE = "pretraining"
# The queue each job goes to; a worker consumes the queues it is started with (all by default).
TASK_QUEUES = {
    RUN_STAGE_TASK: STAGES_QUEUE,
    EVALUATE_TASK: EVALUATIONS_QUEUE,
    PRETRAIN_TASK: PRETRAINING_QUEUE,
}
JOB_QUEUES = (STAGES_QUEUE, EVALUATIONS_QUEUE, PRETRAINING_QUEUE)
# An unreachable broker fails the request (503) within seconds instead of hanging it.
RETRY_POLICY = {"max_retries": 2, "interval_start": 0.2, "interval_step": 0.5, "interval_max": 1.0}


class CeleryStageQueue:
    """Sends ``clare.run_stage(stage_id)``, ``clare.evaluate(**request)`` and ``clare.pretrain(job_id)``
    to the workers, each on its queue (``TASK_QUEUES``)."""

    def __init__(self, settings: Settings) -> None:
        settings.ensure_dirs()
        self.client = Celery("clare-api", broker=settings.broker_url)
        self.client.conf.update(task_serializer="json", accept_content=["json"], task_ignore_result=True)

    def enqueue(self, stage_id: int) -> None:
        self._send(RUN_STAGE_TASK, args=[stage_id])

    def enqueue_evaluation(self, request: EvaluationRequest) -> None:
        self._send(EVALUATE_TASK, kwargs=asdict(request))

    def enqueue_pretraining(self, job_id: int) -> None:
        self._send(PRETRAIN_TASK, args=[job_id])

    def _send(self, task: str, **arguments: Any) -> None:
        self.client.send_task(
            task, queue=TASK_QUEUES[task], ignore_result=True, retry_policy=RETRY_POLICY, **arguments
        )
