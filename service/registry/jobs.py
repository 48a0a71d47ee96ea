"""Jobs that are not stages in the registry (evaluations, pre-training): queued -> running -> done or
failed, each move a conditional UPDATE of the caller's session (none commits), as for stages
(service.registry.transitions).

A worker runs a job while it holds the job's lease (service.registry.leases): a second delivery of a
job someone holds is refused, and a job left running by a dead worker can be taken over once its
lease lapses (``orphaned`` lists them)."""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from clare_client.protocol import JobStatus
from service.registry import leases
from service.registry.models import Job, utcnow
from service.registry.transitions import Progress, move


class JobKind(StrEnum):
    """What the ``jobs.kind`` column holds."""

    EVALUATION = "evaluation"
    PRETRAINING = "pretraining"


UNFINISHED = (JobStatus.QUEUED, JobStatus.RUNNING)


def create(session: Session, kind: JobKind, params: dict[str, Any], policy_id: int | None = None) -> Job:
    """A queued job (added to the session and flushed, so it has its id)."""
    job = Job(
        kind=kind,
        policy_id=policy_id,
        status=JobStatus.QUEUED,
        params=params,
        progress=Progress(JobStatus.QUEUED).to_dict(),
    )
    session.add(job)
    session.flush()
    return job


def start(session: Session, job_id: int) -> bool:
    """queued, or running (its worker was lost) -> running; False when it had finished."""
    return move(
        session,
        Job,
        job_id,
        UNFINISHED,
        status=JobStatus.RUNNING,
        started_at=func.coalesce(Job.started_at, utcnow()),
        progress=Progress("loading").to_dict(),
    )


def report_progress(session: Session, job_id: int, progress: Progress) -> bool:
    """A running job's progress; False when it is no longer running."""
    return move(session, Job, job_id, (JobStatus.RUNNING,), progress=progress.to_dict())


def finish(
    session: Session, job_id: int, result: dict[str, Any], progress: Progress, policy_id: int | None = None
) -> bool:
    """running -> done with its result (and, for a pre-training job, the policy it made)."""
    changes = {} if policy_id is None else {"policy_id": policy_id}
    return move(
        session,
        Job,
        job_id,
        (JobStatus.RUNNING,),
        status=JobStatus.DONE,
        result=result,
        finished_at=utcnow(),
        progress=progress.to_dict(),
        **changes,
    )


def fail(session: Session, job_id: int, reason: str) -> bool:
    """queued or running -> failed, with the reason."""
    return move(
        session,
        Job,
        job_id,
        UNFINISHED,
        status=JobStatus.FAILED,
        error=reason,
        finished_at=utcnow(),
        progress=Progress(JobStatus.FAILED).to_dict(),
    )


def get(session: Session, job_id: int, kind: JobKind, policy_id: int | None = None) -> Job | None:
    """Job ``job_id`` if it is of ``kind`` (and of ``policy_id``, when given)."""
    job = session.get(Job, job_id)
    if job is None or job.kind != kind or (policy_id is not None and job.policy_id != policy_id):
        return None
    return job


def unfinished(session: Session, kind: JobKind) -> list[Job]:
    """The jobs of ``kind`` that are queued or running, oldest first."""
    statement = select(Job).where(Job.kind == kind, Job.status.in_(UNFINISHED)).order_by(Job.id)
    return list(session.scalars(statement))


def orphaned(session: Session, kind: JobKind, now: float) -> list[int]:
    """Jobs of ``kind`` that need a worker: queued or running, with no live lease."""
    ids = [job.id for job in unfinished(session, kind)]
    free = leases.lapsed(session, [leases.job_lease(job_id) for job_id in ids], now)
    return [job_id for job_id in ids if leases.job_lease(job_id) in free]
