"""How the API hands work to the worker: a queue of stage ids and evaluation requests. The stage row
(status queued) is the source of truth; the queue only says "look at stage N now"."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True)
class EvaluationRequest:
    """Simulated rollouts of ``version`` of a policy on every task it has learned (r[n][version])."""

    policy_id: int
    version: int
    rollouts: int
    max_steps: int
    seed: int = 0
    job_id: int | None = None  # the registry's job row the worker reports to (GET .../evaluations/jobs/{id})


class StageQueue(Protocol):
    def enqueue(self, stage_id: int) -> None:
        """Ask a worker to run the queued stage ``stage_id``; raise if the hand-off failed."""
        ...

    def enqueue_evaluation(self, request: EvaluationRequest) -> None:
        """Ask a worker to run an evaluation; raise if the hand-off failed."""
        ...

    def enqueue_pretraining(self, job_id: int) -> None:
        """Ask a worker to run the pre-training job ``job_id``; raise if the hand-off failed."""
        ...


class InProcessStageQueue:
    """Collects stage ids in memory: the API runs without a worker (tests, read-only replicas)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: list[int] = []
        self.evaluations: list[EvaluationRequest] = []
        self.pretraining: list[int] = []

    def enqueue(self, stage_id: int) -> None:
        with self._lock:
            self._pending.append(stage_id)

    def enqueue_evaluation(self, request: EvaluationRequest) -> None:
        with self._lock:
            self.evaluations.append(request)

    def enqueue_pretraining(self, job_id: int) -> None:
        with self._lock:
            self.pretraining.append(job_id)

    def drain(self) -> list[int]:
        """The ids handed over since the last drain, in order."""
        with self._lock:
            pending, self._pending = self._pending, []
        return pending
