"""What runs beside a training stage: its progress in the registry, its lease renewed, cancellation noticed.

All database writes happen on the monitor's own thread, at most once per ``interval_s``, so the
training loop never waits on the database; the loop only reads two flags in its progress callback.
"""

from __future__ import annotations

import logging
import threading
import time

from sqlalchemy.orm import Session, sessionmaker

from service.registry import lifecycle
from service.registry.lifecycle import StageProgress
from worker.lease import PolicyLeases

log = logging.getLogger("clare.worker.monitor")


class StageCancelled(Exception):
    """The stage was cancelled (or otherwise taken out of ``running``) while it trained."""


class LeaseLost(Exception):
    """Another worker holds this policy's lease now, so this one must stop without publishing."""


class StageMonitor:
    """A context manager; pass ``progress`` to ``run_stage``."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        stage_id: int,
        leases: PolicyLeases,
        interval_s: float = 1.0,
    ) -> None:
        self.sessions = sessions
        self.stage_id = stage_id
        self.leases = leases
        self.interval_s = interval_s
        self.cancelled = threading.Event()
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest = StageProgress("loading")
        self._phase: str | None = None
        self._phase_began = time.monotonic()
        self._phase_first_step = 0
        self._thread = threading.Thread(target=self._run, name=f"stage-{stage_id}-monitor", daemon=True)

    def __enter__(self) -> StageMonitor:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def check(self) -> None:
        if self.cancelled.is_set():
            raise StageCancelled(f"stage {self.stage_id} was cancelled")
        if self.lost.is_set():
            raise LeaseLost(f"stage {self.stage_id}: the policy's lease passed to another worker")

    def progress(self, phase: str, step: int, total: int, loss: float) -> None:
        """run_stage's callback: note where training is, and stop it if it should stop."""
        now = time.monotonic()
        if phase != self._phase:  # rates are measured from the phase's first report (a resume may start late)
            self._phase, self._phase_began, self._phase_first_step = phase, now, step
        done = step - self._phase_first_step
        eta = (total - step) * (now - self._phase_began) / done if done > 0 else None
        with self._lock:
            self._latest = StageProgress(phase, step, total, loss, eta)
        self.check()

    def set_phase(self, phase: str) -> None:
        """A phase outside run_stage (loading, saving), written at the next tick."""
        with self._lock:
            self._latest = StageProgress(phase)

    def _tick(self) -> None:
        with self._lock:
            latest = self._latest
        # Written every tick, changed or not: a write that finds the stage no longer running means
        # it was cancelled.
        with self.sessions() as session:
            written = lifecycle.report_progress(session, self.stage_id, latest)
            session.commit()
        if not written:
            self.cancelled.set()
        if not self.leases.renew(self.stage_id):
            self.lost.set()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self._tick()
            except Exception as error:  # a database hiccup must not kill training; the lease has slack
                log.warning("stage %s: progress/lease update failed: %s", self.stage_id, error)
