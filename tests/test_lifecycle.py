"""The stage lifecycle on SQLite and PostgreSQL: each transition moves only the statuses it names,
says whether it did, and leaves one progress record shape; released numbers come back in order."""

from __future__ import annotations

import re

import pytest
from sqlalchemy import CheckConstraint, select
from sqlalchemy.orm import Session

from clare.continual import ClareConfig
from clare_client.protocol import FINAL, LIVE, PENDING, StageStatus
from service.registry import stages
from service.registry.models import Stage
from service.registry.transitions import Progress
from tests.test_registry import policy_with_dataset

PROGRESS_KEYS = {"phase", "step", "total", "loss", "eta_s"}


def _policy(session: Session, name: str = "arm") -> tuple[int, int]:
    policy, dataset = policy_with_dataset(session, name)
    return policy.id, dataset.id


def _stage(session: Session, policy_id: int, dataset_id: int, index: int, status: StageStatus) -> int:
    stage = stages.create(
        session,
        policy_id=policy_id,
        index=index,
        dataset_id=dataset_id,
        hyperparameters={},
        config=ClareConfig(),
    )
    session.flush()
    if status != StageStatus.QUEUED:
        session.execute(Stage.__table__.update().where(Stage.id == stage.id).values(status=status))
    session.commit()
    return stage.id


def _row(session: Session, stage_id: int) -> Stage:
    session.expire_all()
    stage = session.get(Stage, stage_id)
    assert stage is not None
    return stage


def test_the_enum_is_what_the_table_admits() -> None:
    (check,) = [c for c in Stage.__table__.constraints if isinstance(c, CheckConstraint)]
    assert re.findall(r"'(\w+)'", str(check.sqltext)) == [s.value for s in StageStatus]
    assert set(PENDING) | {StageStatus.READY} == set(LIVE) and set(LIVE) | set(FINAL) == set(StageStatus)
    assert not set(PENDING) & set(FINAL)


def test_progress_has_one_shape_and_never_stores_a_loss_json_cannot_hold() -> None:
    assert Progress("loading").to_dict() == {
        "phase": "loading",
        "step": 0,
        "total": 0,
        "loss": None,
        "eta_s": None,
    }
    measured = Progress("adapters", 3, 10, 0.25, 12.3456).to_dict()
    assert measured == {"phase": "adapters", "step": 3, "total": 10, "loss": 0.25, "eta_s": 12.35}
    for bad in (float("nan"), float("inf"), float("-inf")):
        assert Progress("adapters", 1, 2, bad).to_dict()["loss"] is None
    assert Progress.from_dict(measured, "running") == Progress("adapters", 3, 10, 0.25, 12.35)
    assert Progress.from_dict({}, "failed") == Progress("failed")
    assert Progress.from_dict(None, "queued") == Progress("queued")


def test_a_stage_runs_from_queued_to_ready_and_then_nothing_moves_it(session: Session) -> None:
    policy_id, dataset_id = _policy(session)
    stage_id = _stage(session, policy_id, dataset_id, 1, StageStatus.QUEUED)
    created = _row(session, stage_id)
    assert (created.status, created.progress) == ("queued", Progress("queued").to_dict())
    assert stages.next_pending(session, policy_id) == stage_id
    assert stages.queued_count(session) == 1
    assert stages.publish(session, stage_id, record={}, timings={}, artifact_key="k", loss=0.1) is False

    assert stages.claim(session, stage_id) is True
    session.commit()
    claimed = _row(session, stage_id)
    assert (claimed.status, claimed.attempts, claimed.progress["phase"]) == ("running", 1, "loading")
    assert claimed.started_at is not None and stages.queued_count(session) == 0
    assert stages.claim(session, stage_id) is True  # a lost worker's stage is claimed again
    assert stages.report_progress(session, stage_id, Progress("adapters", 2, 4, 0.5, 1.0))
    assert stages.keep_checkpoint(session, stage_id, "resume")
    session.commit()
    running = _row(session, stage_id)
    assert running.attempts == 2 and running.resume_artifact == "resume"
    assert running.progress == {"phase": "adapters", "step": 2, "total": 4, "loss": 0.5, "eta_s": 1.0}

    published = stages.publish(
        session, stage_id, record={"layers": []}, timings={"load": 1.0}, artifact_key="k", loss=float("nan")
    )
    assert published is True
    session.commit()
    ready = _row(session, stage_id)
    assert (ready.status, ready.record, ready.artifact_key, ready.resume_artifact) == (
        "ready",
        {"layers": []},
        "k",
        None,
    )
    assert ready.progress == {"phase": "ready", "step": 1, "total": 1, "loss": None, "eta_s": 0.0}
    assert ready.finished_at is not None and stages.status_of(session, stage_id) == StageStatus.READY
    assert stages.ready_artifacts(session, policy_id, 1) == ["k"]
    for move in (
        lambda: stages.claim(session, stage_id),
        lambda: stages.cancel(session, stage_id, "too late"),
        lambda: stages.fail(session, stage_id, "too late"),
        lambda: stages.report_progress(session, stage_id, Progress("adapters")),
        lambda: stages.keep_checkpoint(session, stage_id, "other"),
    ):
        assert move() is False
    session.commit()
    assert _row(session, stage_id).status == "ready" and stages.next_pending(session, policy_id) is None


@pytest.mark.parametrize("first", [StageStatus.QUEUED, StageStatus.RUNNING])
def test_cancel_and_fail_end_a_pending_stage_once(session: Session, first: StageStatus) -> None:
    policy_id, dataset_id = _policy(session)
    cancelled = _stage(session, policy_id, dataset_id, 1, first)
    failed = _stage(session, policy_id, dataset_id, 2, first)
    assert stages.cancel(session, cancelled, "cancelled by op") is True
    assert stages.fail(session, failed, "ValueError: bad") is True
    session.commit()
    for stage_id, status, error in (
        (cancelled, "cancelled", "cancelled by op"),
        (failed, "failed", "ValueError: bad"),
    ):
        row = _row(session, stage_id)
        assert (row.status, row.error, row.progress) == (status, error, Progress(status).to_dict())
        assert row.finished_at is not None
        assert stages.cancel(session, stage_id, "again") is False
        assert stages.fail(session, stage_id, "again") is False
        assert stages.report_progress(session, stage_id, Progress("adapters")) is False
    session.commit()
    assert _row(session, cancelled).error == "cancelled by op"


def test_released_numbers_go_to_the_next_stage_and_say_what_they_were(session: Session) -> None:
    policy_id, dataset_id = _policy(session)
    assert stages.release_numbers(session, policy_id) == (0, [])
    _stage(session, policy_id, dataset_id, 1, StageStatus.READY)
    _stage(session, policy_id, dataset_id, 2, StageStatus.FAILED)
    _stage(session, policy_id, dataset_id, 3, StageStatus.CANCELLED)
    live, superseded = stages.release_numbers(session, policy_id)
    session.commit()
    assert live == 1
    assert [(s.index, s.status, s.dataset_id) for s in superseded] == [
        (2, "failed", dataset_id),
        (3, "cancelled", dataset_id),
    ]
    assert session.scalars(select(Stage.index).where(Stage.policy_id == policy_id)).all() == [1]
    _stage(session, policy_id, dataset_id, 2, StageStatus.QUEUED)
    _stage(session, policy_id, dataset_id, 3, StageStatus.FAILED)
    assert stages.release_numbers(session, policy_id)[0] == 2  # a queued stage keeps its number
    session.commit()
    pending = session.scalars(select(Stage).where(Stage.index == 2)).one()
    with pytest.raises(ValueError, match="only failed or cancelled"):
        stages.supersede(session, pending)


def test_recovery_finds_the_lowest_pending_stage_of_each_policy(session: Session) -> None:
    first, dataset_a = _policy(session)
    other, dataset_b = _policy(session, "other")
    _stage(session, first, dataset_a, 1, StageStatus.READY)
    lowest_a = _stage(session, first, dataset_a, 2, StageStatus.RUNNING)
    _stage(session, first, dataset_a, 3, StageStatus.QUEUED)
    _stage(session, other, dataset_b, 1, StageStatus.FAILED)
    lowest_b = _stage(session, other, dataset_b, 2, StageStatus.QUEUED)
    assert stages.lowest_pending(session) == [lowest_a, lowest_b]
