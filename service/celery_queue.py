"""The StageQueue of a deployment with workers: messages on the Celery broker the settings name.

Only the broker is needed to send, so the API builds a bare client here instead of importing the
worker package; the task names are the contract between the two.
"""

from __future__ import annotations

from dataclasses import asdict

from celery import Celery

from service.core.config import Settings
from service.jobs import EvaluationRequest

RUN_STAGE_TASK = "clare.run_stage"
EVALUATE_TASK = "clare.evaluate"
PRETRAIN_TASK = "clare.pretrain"
# An unreachable broker fails the request (503) within seconds instead of hanging it.
RETRY_POLICY = {"max_retries": 2, "interval_start": 0.2, "interval_step": 0.5, "interval_max": 1.0}


class CeleryStageQueue:
    """Sends ``clare.run_stage(stage_id)``, ``clare.evaluate(**request)`` and ``clare.pretrain(job_id)``
    to the workers."""

    def __init__(self, settings: Settings) -> None:
        settings.ensure_dirs()
        self.client = Celery("clare-api", broker=settings.broker_url)
        self.client.conf.update(task_serializer="json", accept_content=["json"], task_ignore_result=True)

    def enqueue(self, stage_id: int) -> None:
        self.client.send_task(RUN_STAGE_TASK, args=[stage_id], ignore_result=True, retry_policy=RETRY_POLICY)

    def enqueue_evaluation(self, request: EvaluationRequest) -> None:
        self.client.send_task(
            EVALUATE_TASK, kwargs=asdict(request), ignore_result=True, retry_policy=RETRY_POLICY
        )

    def enqueue_pretraining(self, job_id: int) -> None:
        self.client.send_task(PRETRAIN_TASK, args=[job_id], ignore_result=True, retry_policy=RETRY_POLICY)
