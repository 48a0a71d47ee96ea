"""Evaluation results in the registry: r[n][m], the success rate on the task learned at stage n after
stage m, as the worker's evaluation jobs record them (a re-run of the same cell replaces it)."""

from __future__ import annotations

from sqlalchemy import Row, delete, select
from sqlalchemy.orm import Session

from service.registry.models import Evaluation
from service.registry.paging import EVERYTHING, Window


def record(
    session: Session, policy_id: int, task_index: int, stage_index: int, task: str, rate: float, rollouts: int
) -> None:
    """Cell (``task_index``, ``stage_index``) of the policy's matrix (not committed)."""
    session.execute(
        delete(Evaluation).where(
            Evaluation.policy_id == policy_id,
            Evaluation.task_index == task_index,
            Evaluation.stage_index == stage_index,
        )
    )
    session.add(
        Evaluation(
            policy_id=policy_id,
            task=task,
            task_index=task_index,
            stage_index=stage_index,
            success_rate=rate,
            rollouts=rollouts,
        )
    )


def listed(session: Session, policy_id: int | None, window: Window = EVERYTHING) -> list[Evaluation]:
    """The cells of one policy (None: of every policy), by task and then stage."""
    statement = select(Evaluation).order_by(
        Evaluation.policy_id, Evaluation.task_index, Evaluation.stage_index
    )
    if policy_id is not None:
        statement = statement.where(Evaluation.policy_id == policy_id)
    return list(session.scalars(window.apply(statement)))


def cells(session: Session, policy_id: int | None) -> list[Row[tuple[int, int, int, str, float, int]]]:
    """(policy_id, task_index, stage_index, task, success_rate, rollouts) of ``listed``'s cells, as
    plain rows: a long life's matrix has thousands of cells, and ORM objects of them cost ~0.1 ms each."""
    statement = select(
        Evaluation.policy_id,
        Evaluation.task_index,
        Evaluation.stage_index,
        Evaluation.task,
        Evaluation.success_rate,
        Evaluation.rollouts,
    ).order_by(Evaluation.policy_id, Evaluation.task_index, Evaluation.stage_index)
    if policy_id is not None:
        statement = statement.where(Evaluation.policy_id == policy_id)
    return list(session.execute(statement))
