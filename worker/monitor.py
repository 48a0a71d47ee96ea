"""What runs beside a job (a stage's training, a pre-training run, an evaluation): its progress in the
registry, its lease renewed, cancellation noticed.

All database writes happen on the monitor's own thread, at most once per ``interval_s``, so the
work never waits on the database; it only reads two flags in its progress callback (``check``).
What a kind of job reports to is its own (``report``: service.registry.stages.report_progress or
service.registry.jobs.report_progress, as a function of the session and the progress).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from service.core.errors import registry_unreachable
from service.core.outage import registry_outage
from service.registry.transitions import Progress
from worker.lease import LeaseHolder, LeaseLost

log = logging.getLogger("clare.worker.monitor")

Report = Callable[[Session, Progress], bool]


class Cancelled(Exception):
    """The job left ``running`` while it ran (an operator cancelled the stage)."""


class JobMonitor:
    """A context manager; pass ``progress`` to the work as its ``clare.progress.ProgressFn``."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        what: str,
        report: Report,
        lease: LeaseHolder,
        interval_s: float = 1.0,
    ) -> None:
        self.sessions = sessions
        self.what = what  # "stage 3", "job 7": what the logs and errors name
        self.report = report
        self.lease = lease
        self.interval_s = interval_s
        self.cancelled = threading.Event()
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest = Progress("loading")
        self._phase: str | None = None
        self._phase_began = time.monotonic()
        self._phase_first_step = 0
        self._thread = threading.Thread(target=self._run, name=f"{what}-monitor", daemon=True)

    def __enter__(self) -> JobMonitor:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def check(self) -> None:
        if self.cancelled.is_set():
            raise Cancelled(f"{self.what} was cancelled")
        if self.lost.is_set():
            raise LeaseLost(f"{self.what}: its lease passed to another worker")

    def progress(self, phase: str, step: int, total: int, loss: float) -> None:
        """Note where the work is, and stop it if it should stop."""
        now = time.monotonic()
        if phase != self._phase:  # rates are measured from the phase's first report (a resume may start late)
            self._phase, self._phase_began, self._phase_first_step = phase, now, step
        done = step - self._phase_first_step
        eta = (total - step) * (now - self._phase_began) / done if done > 0 else None
        with self._lock:
            self._latest = Progress(phase, step, total, loss, eta)
        self.check()

    def set_phase(self, phase: str) -> None:
        """A phase without steps (loading, saving), written at the next tick."""
        with self._lock:
            self._latest = Progress(phase)

    def _tick(self) -> None:
        with self._lock:
            latest = self._latest
        # Written every tick, changed or not: a write that finds the job no longer running means it
        # was cancelled.
        with self.sessions() as session:
            written = self.report(session, latest)
            session.commit()
        if not written:
            self.cancelled.set()
        if not self.lease.renew():
            self.lost.set()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self._tick()
            except SQLAlchemyError as error:  # a database hiccup must not kill the work; the lease has slack
                if not registry_unreachable(error):
                    log.warning("%s: progress/lease update failed: %s", self.what, error)
                else:  # once per outage, not once a tick
                    registry_outage.failed(f"{self.what}: progress and lease renewal", error)
            except Exception as error:  # noqa: BLE001 - nor must anything else
                log.warning("%s: progress/lease update failed: %s", self.what, error)
            else:
                registry_outage.ok()
