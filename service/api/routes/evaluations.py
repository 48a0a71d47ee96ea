"""Evaluation results r[n][m]: asked for here, run by the worker's evaluation jobs, listed here."""

from __future__ import annotations

import logging

from fastapi import APIRouter, Depends, status
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.api.deps import Services, audit, get_session, policy_by_name, require, services
from service.core.errors import ApiError
from service.core.security import Principal, Role
from service.evaluations import EvaluationError, plan_evaluation
from service.jobs import EvaluationRequest
from service.registry.models import Evaluation
from service.schemas.common import error_responses
from service.schemas.evaluations import EvaluatedTask, EvaluationCreate, EvaluationJobOut
from service.schemas.modules import EvaluationOut

router = APIRouter(prefix="/v1/policies/{policy}/evaluations", tags=["evaluations"])
log = logging.getLogger("clare.service.evaluations")


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=EvaluationJobOut,
    summary="Evaluate a version in simulation",
    description="Queues simulated (Meta-World) rollouts of the version on every task learned so far; "
    "the results appear in the list below as r[n][m]. Tasks must be Meta-World tasks, named or by "
    "instruction, and the policy's features a Meta-World observation.",
    responses=error_responses(401, 403, 404, 422, 503),
)
def create_evaluation(
    policy: str,
    body: EvaluationCreate,
    session: Session = Depends(get_session),
    svc: Services = Depends(services),
    principal: Principal = Depends(require(Role.operator)),
) -> EvaluationJobOut:
    row = policy_by_name(session, policy)
    try:
        plan = plan_evaluation(session, row, body.version)
    except EvaluationError as error:
        code = 404 if error.code == "unknown_version" else 422
        raise ApiError(code, error.code, error.message) from error
    request = EvaluationRequest(row.id, plan.version, body.rollouts, body.max_steps, body.seed)
    try:
        svc.queue.enqueue_evaluation(request)
    except Exception as error:
        log.error("could not hand an evaluation of %s to the worker: %s", policy, error)
        raise ApiError(503, "queue_unavailable", f"the job queue is unreachable: {error}") from error
    audit(session, principal, "evaluation.create", f"{policy}/evaluations", version=plan.version)
    session.commit()
    return EvaluationJobOut(
        policy=policy,
        version=plan.version,
        rollouts=body.rollouts,
        max_steps=body.max_steps,
        tasks=[EvaluatedTask(task_index=t.stage, task=t.label) for t in plan.learned],
    )


@router.get(
    "",
    response_model=list[EvaluationOut],
    summary="List evaluations",
    responses=error_responses(401, 403, 404),
)
def list_evaluations(
    policy: str, session: Session = Depends(get_session), _: Principal = Depends(require(Role.viewer))
) -> list[Evaluation]:
    row = policy_by_name(session, policy)
    return list(
        session.scalars(
            select(Evaluation)
            .where(Evaluation.policy_id == row.id)
            .order_by(Evaluation.task_index, Evaluation.stage_index)
        )
    )
