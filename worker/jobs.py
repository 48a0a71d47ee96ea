"""Running a job of the ``jobs`` table (a pre-training run, an evaluation): what every kind shares.

``claim`` takes the job's lease and moves it to running, so a second delivery of a job someone runs is
refused and a job whose worker died is taken over once its lease lapses; ``job_monitor`` writes its
progress to its row and renews its lease while it runs (``worker.monitor``). What a kind runs, and
what it records at the end, is its own (``worker.pretraining``, ``worker.evaluation``).
"""

from __future__ import annotations

from sqlalchemy.orm import Session, sessionmaker

from service.registry import jobs, leases
from service.registry.transitions import Progress
from worker.lease import LeaseHolder
from worker.monitor import JobMonitor


def claim(sessions: sessionmaker[Session], job_id: int, lease_s: float) -> LeaseHolder | None:
    """The job's lease, taken, and the job running; None when another worker holds it or the job had
    finished."""
    lease = LeaseHolder(sessions, leases.job_lease(job_id), lease_s)
    if not lease.acquire():
        return None
    with sessions() as session:
        started = jobs.start(session, job_id)
        session.commit()
    if not started:
        lease.release()
        return None
    return lease


def job_monitor(
    sessions: sessionmaker[Session], job_id: int, lease: LeaseHolder, interval_s: float
) -> JobMonitor:
    """The job's monitor: its progress to its row, its lease renewed."""

    def report(session: Session, progress: Progress) -> bool:
        return jobs.report_progress(session, job_id, progress)

    return JobMonitor(sessions, f"job {job_id}", report, lease, interval_s)
