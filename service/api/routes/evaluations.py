"""Evaluation results r[n][m]: asked for here, run by the worker's evaluation jobs, listed here."""

from __future__ import annotations

import logging
from dataclasses import asdict

from fastapi import APIRouter, Response, status
from fastapi.responses import JSONResponse
from sqlalchemy.orm import Session

from clare_client.protocol import JobStatus
from service.api.deps import Operator, PageDep, PathId, PolicyDep, ServicesDep, SessionDep, Viewer, audit
from service.api.idempotency import IdempotencyKey, once
from service.core.errors import ApiError
from service.core.security import Principal
from service.jobs.evaluations import EvaluationError, plan_evaluation
from service.jobs.queue import JobQueue
from service.registry import evaluations, jobs
from service.registry.jobs import JobKind
from service.registry.models import Evaluation, Policy
from service.registry.transitions import Progress
from service.schemas.common import READ_ERRORS, error_responses
from service.schemas.evaluations import EvaluatedTask, EvaluationCreate, EvaluationJobOut, EvaluationJobStatus
from service.schemas.modules import EvaluationOut
from service.schemas.records import ProgressOut

router = APIRouter(prefix="/v1/policies/{policy}/evaluations", tags=["evaluations"])
log = logging.getLogger("clare.service.evaluations")


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=EvaluationJobOut,
    summary="Evaluate a version in simulation",
    description="Queues simulated (Meta-World) rollouts of the version on every task learned so far and "
    "answers with the job's id (follow it at `GET .../evaluations/jobs/{job_id}`); the results appear in "
    "the list below as r[n][m]. Each stage's dataset tasks must be Meta-World tasks, by name (`hammer`, "
    "`hammer-v3`) or by instruction (any case, trailing punctuation ignored); the 422 lists the accepted "
    "ones. The policy's features must be a Meta-World observation: a state of 39 values, or cameras of one "
    "size with the proprioception; a state split over keys (`observation.state` 4 + "
    "`observation.environment_state` 35) counts by their sum, the simulator's values read by the keys in "
    "the policy's order.",
    responses=error_responses(
        401,
        403,
        404,
        409,
        422,
        503,
        invalid=("idempotency_key_reused", "nothing_learned", "not_simulatable", "unknown_sim_task"),
    ),
)
def create_evaluation(
    principal: Operator,
    row: PolicyDep,
    body: EvaluationCreate,
    session: SessionDep,
    svc: ServicesDep,
    idempotency_key: IdempotencyKey = None,
) -> EvaluationJobOut | JSONResponse:
    return once(
        session,
        principal,
        idempotency_key,
        f"evaluations:{row.name}",
        (body.model_dump(),),
        lambda: _create_evaluation(row, body, session, svc.queue, principal),
        EvaluationJobOut,
        status.HTTP_202_ACCEPTED,
    )


def _create_evaluation(
    row: Policy, body: EvaluationCreate, session: Session, queue: JobQueue, principal: Principal
) -> EvaluationJobOut:
    policy = row.name
    try:
        plan = plan_evaluation(session, row, body.version)
    except EvaluationError as error:
        code = 404 if error.code == "unknown_version" else 422
        raise ApiError(code, error.code, error.message) from error
    params = {
        "version": plan.version,
        "rollouts": body.rollouts,
        "max_steps": body.max_steps,
        "seed": body.seed,
    }
    job = jobs.create(session, JobKind.EVALUATION, params, policy_id=row.id)
    audit(
        session, principal, "evaluation.create", f"{policy}/evaluations/jobs/{job.id}", version=plan.version
    )
    session.commit()
    try:
        queue.send_job(JobKind.EVALUATION, job.id)
    except Exception as error:
        log.error("could not hand an evaluation of %s to the worker: %s", policy, error)
        jobs.fail(session, job.id, f"the job queue was unreachable: {error}")
        session.commit()
        raise ApiError(503, "queue_unavailable", f"the job queue is unreachable: {error}") from error
    return EvaluationJobOut(
        job_id=job.id,
        status=JobStatus.QUEUED,
        policy=policy,
        version=plan.version,
        rollouts=body.rollouts,
        max_steps=body.max_steps,
        tasks=[EvaluatedTask(task_index=t.stage, task=t.label) for t in plan.learned],
    )


@router.get(
    "/jobs/{job_id}",
    response_model=EvaluationJobStatus,
    summary="Follow an evaluation job",
    responses=READ_ERRORS,
)
def get_evaluation_job(_: Viewer, row: PolicyDep, job_id: PathId, session: SessionDep) -> EvaluationJobStatus:
    job = jobs.get(session, job_id, JobKind.EVALUATION, row.id)
    if job is None:
        raise ApiError(404, "unknown_evaluation", f"policy {row.name!r} has no evaluation job {job_id}")
    return EvaluationJobStatus(
        job_id=job.id,
        policy=row.name,
        version=int(job.params["version"]),
        status=job.status,
        progress=ProgressOut(**asdict(Progress.from_dict(job.progress, job.status))),
        error=job.error,
        success_rates=(job.result or {}).get("success_rates"),
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
    )


@router.get("", response_model=list[EvaluationOut], summary="List evaluations", responses=READ_ERRORS)
def list_evaluations(
    _: Viewer, row: PolicyDep, response: Response, pg: PageDep, session: SessionDep
) -> list[Evaluation]:
    return pg.finish(evaluations.listed(session, row.id, pg.window), response)
