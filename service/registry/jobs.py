"""The lifecycle of jobs that are not stages (evaluations, pre-training): queued -> running -> done or
failed, each move one conditional UPDATE of the caller's session (none commits), as for stages."""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from sqlalchemy import update
from sqlalchemy.orm import Session

from service.registry.base import utcnow
from service.registry.models import Job


class JobKind(StrEnum):
    EVALUATION = "evaluation"
    PRETRAINING = "pretraining"


class JobStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


def create(session: Session, kind: JobKind, params: dict[str, Any], policy_id: int | None = None) -> Job:
    """A queued job (added to the session and flushed, so it has its id)."""
    job = Job(
        kind=kind, policy_id=policy_id, status=JobStatus.QUEUED, params=params, progress={"phase": "queued"}
    )
    session.add(job)
    session.flush()
    return job


def start(session: Session, job_id: int) -> bool:
    """queued -> running (a redelivered job found running starts again); False when it had finished."""
    return _move(
        session, job_id, (JobStatus.QUEUED, JobStatus.RUNNING), status=JobStatus.RUNNING, started_at=utcnow()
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
