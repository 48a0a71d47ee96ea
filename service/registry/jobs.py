"""The lifecycle of jobs that are not stages (evaluations, pre-training): queued -> running -> done or
failed, each move one conditional UPDATE of the caller's session (none commits), as for stages.

A worker that ``claim``s a job holds it for ``lease_s`` seconds and keeps it by renewing; a job left
running by a dead worker can be claimed again once its lease lapses (``orphaned`` lists them), and a
second delivery of a job someone holds is refused."""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from sqlalchemy import and_, func, or_, select, update
from sqlalchemy.orm import Session
from sqlalchemy.sql.elements import ColumnElement

from clare_client.protocol import JobStatus
from service.registry.base import utcnow
from service.registry.models import Job


class JobKind(StrEnum):
    EVALUATION = "evaluation"
    PRETRAINING = "pretraining"


def create(session: Session, kind: JobKind, params: dict[str, Any], policy_id: int | None = None) -> Job:
    """A queued job (added to the session and flushed, so it has its id)."""
    job = Job(
        kind=kind, policy_id=policy_id, status=JobStatus.QUEUED, params=params, progress={"phase": "queued"}
    )
    session.add(job)
    session.flush()
    return job


def start(session: Session, job_id: int) -> bool:
    """queued -> running, for a job no one else will run (evaluations); False when it had finished."""
    return _move(
        session,
        job_id,
        (JobStatus.QUEUED, JobStatus.RUNNING),
        status=JobStatus.RUNNING,
        started_at=func.coalesce(Job.started_at, utcnow()),
    )


def claim(session: Session, job_id: int, owner: str, now: float, lease_s: float) -> bool:
    """queued, or running under a lapsed lease -> running, held by ``owner`` until ``now + lease_s``."""
    moved = session.execute(
        update(Job)
        .where(Job.id == job_id, _claimable(now))
        .values(
            status=JobStatus.RUNNING,
            owner=owner,
            lease_expires_at=now + lease_s,
            started_at=func.coalesce(Job.started_at, utcnow()),
        )
    )
    return bool(moved.rowcount)


def renew(session: Session, job_id: int, owner: str, now: float, lease_s: float) -> bool:
    """Extend ``owner``'s lease on its running job; False when the job is no longer its own."""
    moved = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.owner == owner, Job.status == JobStatus.RUNNING)
        .values(lease_expires_at=now + lease_s)
    )
    return bool(moved.rowcount)


def orphaned(session: Session, kind: JobKind, now: float) -> list[int]:
    """Jobs of ``kind`` that need a worker: queued, or running under a lapsed lease."""
    return list(session.scalars(select(Job.id).where(Job.kind == kind, _claimable(now)).order_by(Job.id)))


def _claimable(now: float) -> ColumnElement[bool]:
    return or_(
        Job.status == JobStatus.QUEUED, and_(Job.status == JobStatus.RUNNING, Job.lease_expires_at < now)
    )


def report_progress(session: Session, job_id: int, progress: dict[str, Any]) -> bool:
    return _move(session, job_id, (JobStatus.RUNNING,), progress=progress)


def finish(session: Session, job_id: int, result: dict[str, Any], **changes: Any) -> bool:
    """running -> done with its result."""
    return _move(
        session,
        job_id,
        (JobStatus.RUNNING,),
        status=JobStatus.DONE,
        result=result,
        finished_at=utcnow(),
        **changes,
    )


def fail(session: Session, job_id: int, reason: str) -> bool:
    """queued or running -> failed, with the reason."""
    return _move(
        session,
        job_id,
        (JobStatus.QUEUED, JobStatus.RUNNING),
        status=JobStatus.FAILED,
        error=reason,
        finished_at=utcnow(),
        progress={"phase": JobStatus.FAILED},
    )


def _move(session: Session, job_id: int, allowed: tuple[JobStatus, ...], **values: Any) -> bool:
    moved = session.execute(update(Job).where(Job.id == job_id, Job.status.in_(allowed)).values(**values))
    return bool(moved.rowcount)
