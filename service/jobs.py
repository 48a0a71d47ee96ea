"""How the API hands work to the worker: a queue of stage ids. The stage row (status queued) is the
source of truth; the queue only says "look at stage N now"."""

from __future__ import annotations

import threading
from typing import Protocol


class StageQueue(Protocol):
    def enqueue(self, stage_id: int) -> None:
        """Ask a worker to run the queued stage ``stage_id``; raise if the hand-off failed."""
        ...


class InProcessStageQueue:
    """Collects stage ids in memory: the API runs without a worker (tests, read-only replicas)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: list[int] = []

    def enqueue(self, stage_id: int) -> None:
        with self._lock:
            self._pending.append(stage_id)

    def drain(self) -> list[int]:
        """The ids handed over since the last drain, in order."""
        with self._lock:
            pending, self._pending = self._pending, []
        return pending
