"""Stages in the registry: a stage's lifecycle and the queries about stages.

    queued --claim--> running --publish--> ready
      |                  |
      +--- cancel -------+---> cancelled
      +--- fail ---------+---> failed
    failed or cancelled after the last live stage --supersede--> deleted (its number released)

The API routes, the worker, its start-up recovery and the dashboard all go through this module; the
statuses are clare_client.protocol's (StageStatus, PENDING, LIVE, FINAL). Each transition is a move
of service.registry.transitions (one conditional UPDATE of the caller's session, never committed),
so of two parties racing (a worker publishing, an operator cancelling) exactly one wins.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, defer

from clare.continual.config import ClareConfig
from clare_client.protocol import LIVE, PENDING, StageStatus
from service.registry.models import Dataset, Policy, Stage, utcnow
from service.registry.paging import EVERYTHING, Window
from service.registry.transitions import Progress, move


@dataclass(frozen=True)
class Superseded:
    """A failed or cancelled stage that gave its number back: what the audit log keeps of it."""

    index: int
    status: str
    error: str | None
    dataset_id: int


SUMMARY_Z = 12  # z-scores per layer a stage's summary keeps: the lowest


def summarize(record: dict[str, Any]) -> dict[str, Any]:
    """What the dashboard shows of a stage record: tasks, sizes and warnings, and per layer its
    decision and the SUMMARY_Z lowest z-scores as (stage j, z against D_j), lowest first."""
    layers = record.get("layers", [])
    return {
        "tasks": list(record.get("tasks") or []),
        "adapters_added": record.get("adapters_added"),
        "warnings": [dict(warning) for warning in record.get("warnings") or []],
        "adapter_parameters": sum(int(layer.get("adapter_parameters", 0)) for layer in layers),
        "discriminator_parameters": sum(int(layer.get("discriminator_parameters", 0)) for layer in layers),
        "layers": [
            {
                "name": layer["name"],
                "expanded": bool(layer["expanded"]),
                "adapter": int(layer["adapter"]),
                "reason": str(layer.get("reason", "")),
                "earlier": len(layer.get("z_scores", [])),
                "lowest": sorted(
                    ([j, float(z)] for j, z in enumerate(layer.get("z_scores", []), start=1)),
                    key=lambda pair: pair[1],
                )[:SUMMARY_Z],
            }
            for layer in layers
        ],
    }


def configuration(policy: Policy, hyperparameters: dict[str, Any]) -> ClareConfig:
    """What a stage of ``policy`` with ``hyperparameters`` trains with: the policy's CLARE
    configuration updated by them (ValueError or TypeError when they are unknown or invalid)."""
    return ClareConfig.from_dict({**(policy.policy_config.get("clare") or {}), **hyperparameters})


def create(
    session: Session,
    *,
    policy_id: int,
    index: int,
    dataset_id: int,
    hyperparameters: dict[str, Any],
    config: ClareConfig,
) -> Stage:
    """A new queued stage ``index`` that will learn the dataset with ``config`` (``configuration``;
    added to the session)."""
    stage = Stage(
        policy_id=policy_id,
        index=index,
        status=StageStatus.QUEUED,
        progress=Progress(StageStatus.QUEUED).to_dict(),
        hyperparameters=hyperparameters,
        config=config,
        dataset_id=dataset_id,
        timings={},
    )
    session.add(stage)
    return stage


def create_imported(
    session: Session, *, record: dict[str, Any], timings: dict[str, Any], artifact_key: str, **asked: Any
) -> Stage:
    """A stage learned elsewhere and brought in by an export archive (``asked``: what ``create``
    takes): ready from the start, with the record and artifacts it was published with (added to the
    session)."""
    stage = create(session, **asked)
    loss = record.get("adapter_loss")
    stage.status = StageStatus.READY
    stage.progress = Progress(
        StageStatus.READY, 1, 1, loss if isinstance(loss, float) else None, 0.0
    ).to_dict()
    stage.record, stage.timings, stage.artifact_key = record, timings, artifact_key
    stage.summary = summarize(record)
    stage.started_at = stage.finished_at = utcnow()
    return stage


def supersede(session: Session, stage: Stage) -> Superseded:
    """Delete a failed or cancelled stage so that its number is free again."""
    if stage.status not in (StageStatus.FAILED, StageStatus.CANCELLED):
        raise ValueError(f"stage {stage.index} is {stage.status}; only failed or cancelled stages give way")
    gone = Superseded(stage.index, stage.status, stage.error, stage.dataset_id)
    session.delete(stage)
    return gone


def withdraw(session: Session, stage: Stage) -> None:
    """Delete a queued stage that never reached a worker (its hand-off failed), freeing its number."""
    if stage.status != StageStatus.QUEUED:
        raise ValueError(f"stage {stage.index} is {stage.status}; only a queued stage is withdrawn")
    session.delete(stage)


def release_numbers(session: Session, policy_id: int) -> tuple[int, list[Superseded]]:
    """The highest stage number still in use, and the failed or cancelled stages after it, superseded.

    Stage numbers are version numbers, so those stages give their numbers back to the next stage;
    otherwise one failure would stop the policy from ever learning again.
    """
    live = (
        session.scalar(
            select(func.max(Stage.index)).where(Stage.policy_id == policy_id, Stage.status.in_(LIVE))
        )
        or 0
    )
    # Not LIVE: one committed by a concurrent request since ``live`` was read is left alone (the caller's
    # stage then collides with its number, and the caller numbers again).
    after = session.scalars(
        select(Stage).where(Stage.policy_id == policy_id, Stage.index > live, Stage.status.not_in(LIVE))
    )
    superseded = [supersede(session, stage) for stage in after]
    session.flush()
    return live, superseded


def claim(session: Session, stage_id: int) -> bool:
    """queued or running (its worker was lost) -> running, one more attempt; False if it is neither."""
    return move(
        session,
        Stage,
        stage_id,
        PENDING,
        status=StageStatus.RUNNING,
        attempts=Stage.attempts + 1,
        started_at=utcnow(),
        error=None,
        progress=Progress("loading").to_dict(),
    )


def report_progress(session: Session, stage_id: int, progress: Progress) -> bool:
    """A running stage's progress; False when it is no longer running (cancelled, say)."""
    return move(session, Stage, stage_id, (StageStatus.RUNNING,), progress=progress.to_dict())


def intend_checkpoint(session: Session, stage_id: int, key: str) -> bool:
    """Name the checkpoint blob ``key`` as stray before it is written, so a worker killed while writing
    or recording it leaves a blob the stage names; False when the stage is no longer running."""
    return move(session, Stage, stage_id, (StageStatus.RUNNING,), stray_artifact=key)


def keep_checkpoint(session: Session, stage_id: int, key: str) -> bool:
    """Point a running stage at its newest training checkpoint; the one it replaces becomes the stray,
    for the caller to delete next. False when the stage is no longer running."""
    # SET's right-hand side reads the row as it was before the UPDATE (PostgreSQL and SQLite alike).
    return move(
        session,
        Stage,
        stage_id,
        (StageStatus.RUNNING,),
        resume_artifact=key,
        stray_artifact=Stage.resume_artifact,
    )


def checkpoint_blobs(session: Session, stage_id: int) -> tuple[str | None, str | None]:
    """The stage's checkpoint to resume from and its stray checkpoint (either may be None)."""
    resume, stray = session.execute(
        select(Stage.resume_artifact, Stage.stray_artifact).where(Stage.id == stage_id)
    ).one()
    return resume, stray


def clear_stray(session: Session, stage_id: int, key: str) -> None:
    """The stray checkpoint ``key`` is deleted; the row stops naming it (unless a save named another)."""
    session.execute(
        update(Stage).where(Stage.id == stage_id, Stage.stray_artifact == key).values(stray_artifact=None)
    )


def forget_checkpoint(session: Session, stage_id: int) -> None:
    """The stage has no training checkpoint to resume from and no stray one (any status)."""
    session.execute(
        update(Stage).where(Stage.id == stage_id).values(resume_artifact=None, stray_artifact=None)
    )


def publish(
    session: Session,
    stage_id: int,
    *,
    record: dict[str, Any],
    timings: dict[str, Any],
    artifact_key: str,
    loss: float,
) -> bool:
    """running -> ready with its record and artifacts; False when it left running meanwhile."""
    return move(
        session,
        Stage,
        stage_id,
        (StageStatus.RUNNING,),
        status=StageStatus.READY,
        record=record,
        summary=summarize(record),
        timings=timings,
        artifact_key=artifact_key,
        resume_artifact=None,
        stray_artifact=Stage.resume_artifact,  # the last checkpoint, for the worker's discard to delete
        finished_at=utcnow(),
        error=None,
        progress=Progress(StageStatus.READY, step=1, total=1, loss=loss, eta_s=0.0).to_dict(),
    )


def fail(session: Session, stage_id: int, reason: str) -> bool:
    """queued or running -> failed, with the reason; False when it had finished already."""
    return _finish(session, stage_id, StageStatus.FAILED, reason)


def cancel(session: Session, stage_id: int, reason: str) -> bool:
    """queued or running -> cancelled (a running stage stops at its next progress report)."""
    return _finish(session, stage_id, StageStatus.CANCELLED, reason)


def _finish(session: Session, stage_id: int, status: StageStatus, reason: str) -> bool:
    return move(
        session,
        Stage,
        stage_id,
        PENDING,
        status=status,
        error=reason,
        finished_at=utcnow(),
        progress=Progress(status).to_dict(),
    )


def status_of(session: Session, stage_id: int) -> StageStatus:
    return StageStatus(session.scalars(select(Stage.status).where(Stage.id == stage_id)).one())


def next_pending(session: Session, policy_id: int) -> int | None:
    """The policy's lowest pending stage: the one its worker trains next."""
    return session.scalars(
        select(Stage.id)
        .where(Stage.policy_id == policy_id, Stage.status.in_(PENDING))
        .order_by(Stage.index)
        .limit(1)
    ).first()


def finished_strays(session: Session) -> list[tuple[int, str]]:
    """(stage id, key) of every stray checkpoint a stage no longer pending names: its worker was killed
    between publishing (or failing) the stage and deleting the stage's last checkpoint."""
    rows = session.execute(
        select(Stage.id, Stage.stray_artifact).where(
            Stage.stray_artifact.is_not(None), Stage.status.not_in(PENDING)
        )
    )
    return [(stage_id, key) for stage_id, key in rows.all()]


def lowest_pending(session: Session) -> list[int]:
    """The lowest pending stage of every policy that has one, by policy."""
    lowest = (
        select(Stage.policy_id, func.min(Stage.index).label("index"))
        .where(Stage.status.in_(PENDING))
        .group_by(Stage.policy_id)
        .subquery()
    )
    return list(
        session.scalars(
            select(Stage.id)
            .join(lowest, (Stage.policy_id == lowest.c.policy_id) & (Stage.index == lowest.c.index))
            .order_by(Stage.policy_id)
        )
    )


def ready_artifacts(session: Session, policy_id: int, version: int) -> list[str | None]:
    """The artifact keys of the policy's ready stages 1..``version``, by index."""
    return list(
        session.scalars(
            select(Stage.artifact_key)
            .where(Stage.policy_id == policy_id, Stage.status == StageStatus.READY, Stage.index <= version)
            .order_by(Stage.index)
        )
    )


def queued_count(session: Session) -> int:
    """Stages queued and not yet running, over all policies."""
    return int(session.scalar(select(func.count()).where(Stage.status == StageStatus.QUEUED)) or 0)


def get(session: Session, stage_id: int) -> Stage | None:
    return session.get(Stage, stage_id)


def policy_of(session: Session, stage_id: int) -> int:
    return session.scalars(select(Stage.policy_id).where(Stage.id == stage_id)).one()


def by_number(session: Session, policy_id: int, index: int) -> Stage | None:
    """The policy's stage ``index``."""
    return session.scalars(select(Stage).where(Stage.policy_id == policy_id, Stage.index == index)).first()


def listed(
    session: Session, policy_id: int, window: Window = EVERYTHING, *, records: bool = True
) -> list[Stage]:
    """The policy's stages by number; without ``records`` their records stay in the database (reading
    and parsing them is most of a list's cost late in a policy's life), and touching one raises rather
    than loading it row by row."""
    statement = select(Stage).where(Stage.policy_id == policy_id).order_by(Stage.index)
    if not records:
        statement = statement.options(defer(Stage.record, raiseload=True))
    return list(session.scalars(window.apply(statement)))


def with_datasets(
    session: Session,
    policy_id: int | None = None,
    statuses: tuple[StageStatus, ...] | None = None,
    up_to: int | None = None,
    window: Window = EVERYTHING,
    summaries: bool = False,
) -> list[tuple[Stage, Dataset]]:
    """Stages and the datasets they learn, by policy and number: one policy's (None: every policy's),
    of ``statuses`` only and numbered at most ``up_to`` when they are given, within ``window``; with
    ``summaries`` the records stay unread (their summaries are what the caller reads)."""
    statement = (
        select(Stage, Dataset)
        .join(Dataset, Stage.dataset_id == Dataset.id)
        .order_by(Stage.policy_id, Stage.index)
    )
    if summaries:
        statement = statement.options(defer(Stage.record))
    if policy_id is not None:
        statement = statement.where(Stage.policy_id == policy_id)
    if statuses is not None:
        statement = statement.where(Stage.status.in_(statuses))
    if up_to is not None:
        statement = statement.where(Stage.index <= up_to)
    return [(stage, dataset) for stage, dataset in session.execute(window.apply(statement))]


def counts(session: Session, policy_id: int) -> dict[str, int]:
    """Status -> how many of the policy's stages are in it."""
    counted = session.execute(
        select(Stage.status, func.count()).where(Stage.policy_id == policy_id).group_by(Stage.status)
    )
    return {status: count for status, count in counted}


def status_counts(session: Session) -> dict[tuple[int, str], int]:
    """(policy id, status) -> how many of the policy's stages are in it."""
    counted = session.execute(
        select(Stage.policy_id, Stage.status, func.count()).group_by(Stage.policy_id, Stage.status)
    )
    return {(policy_id, status): count for policy_id, status, count in counted}


def published(session: Session, stage_id: int) -> tuple[StageStatus, str | None]:
    """The stage's status and artifacts, read afresh."""
    status, key = session.execute(select(Stage.status, Stage.artifact_key).where(Stage.id == stage_id)).one()
    return StageStatus(status), key
