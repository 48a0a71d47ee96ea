"""A worker's hold on a job that is not a stage (a pre-training run): claimed with one conditional
UPDATE, renewed from a thread every third of the lease while the job runs, and given up by dying. A
job whose worker died is claimed again once the lease lapses; a worker that lost its lease (it stalled
past it and another took over) stops at its next check instead of finishing the job twice."""

from __future__ import annotations

import threading
import time
from types import TracebackType

from sqlalchemy.orm import Session, sessionmaker

from service.registry import jobs
from worker.lease import worker_identity
from worker.monitor import LeaseLost


class JobLease:
    def __init__(self, sessions: sessionmaker[Session], job_id: int, lease_s: float) -> None:
        self.sessions = sessions
        self.job_id = job_id
        self.lease_s = lease_s
        self.owner = worker_identity()
        self.lost = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def claim(self) -> bool:
        """Take the job if it is queued or its holder's lease lapsed; False when it is not to be run."""
        with self.sessions() as session:
            taken = jobs.claim(session, self.job_id, self.owner, time.time(), self.lease_s)
            session.commit()
        return taken

    def renew(self, session: Session) -> None:
        """Renew in ``session`` (the caller commits); LeaseLost when the job is no longer ours."""
        if not jobs.renew(session, self.job_id, self.owner, time.time(), self.lease_s):
            self.lost = True
            raise LeaseLost(f"job {self.job_id}: its lease passed to another worker")

    def check(self) -> None:
        if self.lost:
            raise LeaseLost(f"job {self.job_id}: its lease passed to another worker")

    def __enter__(self) -> JobLease:
        self._thread = threading.Thread(target=self._keep, name=f"job-{self.job_id}-lease", daemon=True)
        self._thread.start()
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _keep(self) -> None:
        while not self._stop.wait(self.lease_s / 3):
            try:
                with self.sessions() as session:
                    self.renew(session)
                    session.commit()
            except LeaseLost:
                return
