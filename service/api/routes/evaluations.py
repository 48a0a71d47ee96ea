"""Evaluation results r[n][m] (written by the worker's evaluation jobs)."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.api.deps import get_session, policy_by_name, require
from service.core.security import Principal, Role
from service.registry.models import Evaluation
from service.schemas.common import error_responses
from service.schemas.modules import EvaluationOut

router = APIRouter(prefix="/v1/policies/{policy}/evaluations", tags=["evaluations"])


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
