"""The registry's constraints make impossible states impossible, on SQLite and PostgreSQL."""

from __future__ import annotations

import pytest
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from clare_client.protocol import Role
from service.core.security import hash_key
from service.registry.keys import create_api_key
from service.registry.models import (
    Adapter,
    ApiKey,
    Dataset,
    Discriminator,
    Evaluation,
    Policy,
    Stage,
    StageZScore,
)


def policy_with_dataset(session: Session, name: str = "arm") -> tuple[Policy, Dataset]:
    """A policy and one dataset of it, committed."""
    policy = Policy(name=name, feature_schema={"state_dim": 4, "action_dim": 2})
    session.add(policy)
    session.flush()
    dataset = Dataset(
        policy_id=policy.id,
        sha256="a" * 64,
        format="hdf5",
        tasks=["push"],
        num_episodes=1,
        num_frames=10,
        size_bytes=100,
        fps=10,
        artifact_key="a" * 64,
    )
    session.add(dataset)
    session.commit()
    return policy, dataset


def _world(session: Session) -> tuple[Policy, Dataset, Stage, Adapter]:
    policy, dataset = policy_with_dataset(session)
    stage = Stage(policy_id=policy.id, index=1, dataset_id=dataset.id)
    session.add(stage)
    session.flush()
    adapter = Adapter(policy_id=policy.id, layer="proj_state", index=0, stage_id=stage.id, num_params=10)
    session.add(adapter)
    session.flush()
    session.commit()
    return policy, dataset, stage, adapter


def _rejects(session: Session, row: object) -> None:
    session.add(row)
    with pytest.raises(IntegrityError):
        session.flush()
    session.rollback()


def test_defaults_of_a_new_stage(session: Session) -> None:
    _, _, stage, _ = _world(session)
    assert (stage.status, stage.progress, stage.record, stage.error) == ("queued", {}, None, None)


def test_duplicates_are_impossible(session: Session) -> None:
    policy, dataset, stage, adapter = _world(session)
    _rejects(session, Policy(name="arm", feature_schema={}))
    _rejects(
        session,
        Dataset(
            policy_id=policy.id,
            sha256="a" * 64,
            format="lerobot",
            tasks=[],
            num_episodes=1,
            num_frames=1,
            size_bytes=1,
            fps=1,
            artifact_key="a" * 64,
        ),
    )
    _rejects(session, Stage(policy_id=policy.id, index=1, dataset_id=dataset.id))
    _rejects(
        session, Adapter(policy_id=policy.id, layer="proj_state", index=0, stage_id=stage.id, num_params=1)
    )
    disc = dict(policy_id=policy.id, layer="proj_state", stage_id=stage.id, running_mean=0.0, running_std=1.0)
    session.add(Discriminator(**disc, adapter_id=adapter.id, auxiliary=False))
    session.commit()
    _rejects(session, Discriminator(**disc, adapter_id=adapter.id, auxiliary=True))
    evaluation = dict(policy_id=policy.id, task="push", task_index=1, stage_index=1, rollouts=5)
    session.add(Evaluation(**evaluation, success_rate=0.5))
    session.commit()
    _rejects(session, Evaluation(**evaluation, success_rate=0.9))
    first = session.scalars(select(Discriminator)).one()
    session.add(
        StageZScore(stage_id=stage.id, layer="proj_state", discriminator_id=first.id, z=1.0, mean_error=0.1)
    )
    session.commit()
    _rejects(
        session,
        StageZScore(stage_id=stage.id, layer="proj_state", discriminator_id=first.id, z=2.0, mean_error=0.2),
    )


def test_enumerations_are_checked_by_the_database(session: Session) -> None:
    policy, dataset, _, _ = _world(session)
    _rejects(session, Stage(policy_id=policy.id, index=2, dataset_id=dataset.id, status="finished"))
    _rejects(session, ApiKey(key_hash="b" * 64, prefix="clare_x", role="root"))
    _rejects(
        session,
        Dataset(
            policy_id=policy.id,
            sha256="c" * 64,
            format="csv",
            tasks=[],
            num_episodes=1,
            num_frames=1,
            size_bytes=1,
            fps=1,
            artifact_key="c" * 64,
        ),
    )


def test_links_must_point_at_existing_rows(session: Session) -> None:
    policy, _, _, _ = _world(session)
    _rejects(session, Stage(policy_id=policy.id, index=5, dataset_id=12345))
    _rejects(session, Adapter(policy_id=policy.id, layer="x", index=0, stage_id=12345, num_params=1))


def test_api_keys_store_only_a_hash(session: Session) -> None:
    row, plaintext = create_api_key(session, Role.robot, "arm")
    session.commit()
    stored = session.get(ApiKey, row.id)
    assert stored.key_hash == hash_key(plaintext) and plaintext not in (stored.key_hash, stored.prefix)
    assert stored.prefix == plaintext[:12] and stored.revoked_at is None
    second, other = create_api_key(session, Role.robot, "arm")
    assert other != plaintext and second.key_hash != stored.key_hash
