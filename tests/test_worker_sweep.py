"""The periodic sweep and the registry retry, on SQLite and PostgreSQL: a stage is re-sent only when no
live lease covers it, only by an idle worker, only after a whole interval, and not again too soon;
registry writes outlive an outage and a refused statement is not retried."""

from __future__ import annotations

from typing import Any

import pytest
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from clare_client.protocol import StageStatus
from service.registry import jobs, leases
from service.registry.jobs import JobKind
from service.registry.models import Lease as LeaseRow
from service.registry.models import Stage
from service.registry.transitions import Progress
from tests.test_lifecycle import _policy, _stage
from worker.lease import LeaseHolder
from worker.retry import with_registry_retry
from worker.sweep import Sweeper, stranded_stages


class _Clock:
    def __init__(self) -> None:
        self.now = 1_000_000.0

    def __call__(self) -> float:
        return self.now


def _sweeper(session: Session, clock: _Clock, idle: list[bool], sent: list[tuple[str, int]]) -> Sweeper:
    sessions = sessionmaker(bind=session.get_bind())
    return Sweeper(
        sessions,
        send_stage=lambda i: sent.append(("stage", i)),
        send_job=lambda kind, i: sent.append((kind, i)),
        idle=lambda: idle[0],
        resend_after_s=60.0,
        clock=clock,
    )


def test_only_stages_no_live_lease_covers_are_stranded(session: Session) -> None:
    policy_id, dataset_id = _policy(session)
    running = _stage(session, policy_id, dataset_id, 1, StageStatus.RUNNING)
    _stage(session, policy_id, dataset_id, 2, StageStatus.QUEUED)  # behind stage 1: not the lowest
    other_policy, other_dataset = _policy(session, "other")
    ready = _stage(session, other_policy, other_dataset, 1, StageStatus.READY)
    assert ready and stranded_stages(session, 100.0) == [running]  # no lease row at all
    session.add(LeaseRow(name=leases.policy_lease(policy_id), owner="w1", expires_at=200.0))
    session.commit()
    assert stranded_stages(session, 100.0) == []  # held
    assert stranded_stages(session, 300.0) == [running]  # lapsed


def test_a_stranded_stage_is_resent_after_a_whole_interval_by_an_idle_worker_only(session: Session) -> None:
    policy_id, dataset_id = _policy(session)
    stage = _stage(session, policy_id, dataset_id, 1, StageStatus.QUEUED)
    clock, idle, sent = _Clock(), [True], []
    sweeper = _sweeper(session, clock, idle, sent)
    assert sweeper.sweep() == []  # first seen: its message may be on its way
    clock.now += 15
    assert sweeper.sweep() == [("stage", stage)] and sent == [("stage", stage)]
    clock.now += 15
    assert sweeper.sweep() == []  # not again before resend_after_s
    clock.now += 60
    assert sweeper.sweep() == [("stage", stage)]
    idle[0] = False
    clock.now += 100
    assert sweeper.sweep() == []  # busy: it could not take the stage anyway
    idle[0] = True
    clock.now += 15
    assert sweeper.sweep() == []  # a busy spell resets what it had seen
    clock.now += 15
    assert sweeper.sweep() == [("stage", stage)]


def test_a_live_lease_keeps_the_sweep_away(session: Session) -> None:
    policy_id, dataset_id = _policy(session)
    _stage(session, policy_id, dataset_id, 1, StageStatus.RUNNING)
    clock, sent = _Clock(), []
    sessions = sessionmaker(bind=session.get_bind())
    lease = LeaseHolder(sessions, leases.policy_lease(policy_id), ttl_s=1e9, owner="live-worker")
    assert lease.acquire()
    sweeper = _sweeper(session, clock, [True], sent)
    for _ in range(3):
        sweeper.sweep()
        clock.now += 100
    assert sent == []


def test_jobs_of_every_kind_without_a_live_lease_are_resent(session: Session) -> None:
    policy_id, _ = _policy(session)
    evaluation = jobs.create(session, JobKind.EVALUATION, {"version": 1}, policy_id=policy_id).id
    pretraining = jobs.create(session, JobKind.PRETRAINING, {}).id
    done = jobs.create(session, JobKind.EVALUATION, {"version": 1}, policy_id=policy_id).id
    session.commit()
    assert jobs.start(session, done) and jobs.finish(session, done, {}, Progress("done"))
    session.commit()
    clock, sent = _Clock(), []
    sessions = sessionmaker(bind=session.get_bind())
    held = LeaseHolder(sessions, leases.job_lease(pretraining), ttl_s=1e9, owner="live-worker")
    assert held.acquire() and jobs.start(session, pretraining)
    session.commit()
    sweeper = _sweeper(session, clock, [True], sent)
    sweeper.sweep()
    clock.now += 15
    assert sweeper.sweep() == [(JobKind.EVALUATION, evaluation)]  # the pre-training job is held
    held.release()
    clock.now += 15
    assert sweeper.sweep() == []  # seen for the first time
    clock.now += 15
    assert sweeper.sweep() == [(JobKind.PRETRAINING, pretraining)]


class _Flaky:
    def __init__(self, failures: int, error: Exception) -> None:
        self.failures = failures
        self.error = error
        self.calls = 0

    def __call__(self) -> str:
        self.calls += 1
        if self.calls <= self.failures:
            raise self.error
        return "done"


DOWN = OperationalError("UPDATE stages", {}, Exception("connection refused"))


def test_a_registry_write_is_retried_through_an_outage() -> None:
    clock, sleeps = _Clock(), []

    def sleep(seconds: float) -> None:
        sleeps.append(seconds)
        clock.now += seconds

    flaky = _Flaky(5, DOWN)
    assert with_registry_retry(flaky, "publish", 60.0, sleep=sleep, clock=clock) == "done"
    assert flaky.calls == 6 and sleeps == [0.5, 1.0, 2.0, 4.0, 5.0]


def test_the_retry_gives_up_after_its_budget_and_never_retries_a_refusal() -> None:
    clock: Any = _Clock()

    def sleep(seconds: float) -> None:
        clock.now += seconds

    with pytest.raises(OperationalError):
        with_registry_retry(_Flaky(1000, DOWN), "publish", 10.0, sleep=sleep, clock=clock)
    refused = _Flaky(1, IntegrityError("INSERT", {}, Exception("duplicate")))
    with pytest.raises(IntegrityError):
        with_registry_retry(refused, "publish", 60.0, sleep=sleep, clock=clock)
    assert refused.calls == 1


def test_a_publish_retried_after_its_commit_went_through_is_not_a_cancellation(
    session: Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The connection may break after the database committed the publish but before it said so; the
    retry then finds the stage ready with this attempt's artifact and must not report it cancelled."""
    from types import SimpleNamespace

    from worker import pipeline

    policy_id, dataset_id = _policy(session)
    stage_id = _stage(session, policy_id, dataset_id, 1, StageStatus.READY)
    session.execute(Stage.__table__.update().where(Stage.id == stage_id).values(artifact_key="abc"))
    session.commit()
    context = SimpleNamespace(sessions=sessionmaker(bind=session.get_bind()))
    stage = SimpleNamespace(id=stage_id, policy_id=policy_id, index=1)
    record = SimpleNamespace(to_dict=lambda: {}, adapter_loss=0.0)
    pipeline._publish(context, stage, record, "abc", {})  # type: ignore[arg-type]
    with pytest.raises(pipeline.Cancelled):
        pipeline._publish(context, stage, record, "another-attempt", {})  # type: ignore[arg-type]
