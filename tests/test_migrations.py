"""Alembic upgrade and downgrade on SQLite and PostgreSQL, and the migrated schema matches the models."""

from __future__ import annotations

import json
from typing import Any

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import Connection, create_engine, inspect, text

from service.core.config import Settings
from service.registry import (
    migrate,
    models,  # noqa: F401
)
from service.registry.models import Base


def _round_trip(url: str) -> None:
    migrate.upgrade(url)
    assert migrate.current_revision(url) == migrate.head_revision(url)
    engine = create_engine(url)
    try:
        tables = set(inspect(engine).get_table_names())
        assert set(Base.metadata.tables) <= tables
        with engine.connect() as connection:
            diff = compare_metadata(MigrationContext.configure(connection), Base.metadata)
        assert diff == [], f"models and migrations disagree: {diff}"
    finally:
        engine.dispose()

    migrate.downgrade(url, "base")
    assert migrate.current_revision(url) is None
    engine = create_engine(url)
    try:
        assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    finally:
        engine.dispose()

    migrate.upgrade(url)
    assert migrate.current_revision(url) == migrate.head_revision(url)


def test_sqlite_upgrade_downgrade_upgrade(settings: Settings) -> None:
    _round_trip(settings.database_url)


@pytest.mark.postgres
def test_postgres_upgrade_downgrade_upgrade(postgres_url: str) -> None:
    _round_trip(postgres_url)


def _rows(url: str, query: str) -> list[tuple[Any, ...]]:
    engine = create_engine(url)
    try:
        with engine.connect() as connection:
            return [tuple(row) for row in connection.execute(text(query))]
    finally:
        engine.dispose()


def _insert(connection: Connection, table: str, **values: Any) -> None:
    columns = [
        sa.column(k, sa.JSON) if isinstance(v, dict | list) else sa.column(k) for k, v in values.items()
    ]
    rows = sa.table(table, *columns, sa.column("created_at"))
    connection.execute(sa.insert(rows).values(created_at=sa.func.now(), **values))


def _carry(url: str) -> None:
    """A registry written by revision 0009 (a dataset with its status, a stage, a policy's lease and a
    job's) keeps everything through the revisions since, and back."""
    migrate.upgrade(url, "0009")
    engine = create_engine(url)
    clare = {"gamma": 2.5, "adapter_steps": 300}
    with engine.begin() as connection:
        _insert(
            connection,
            "policies",
            id=1,
            name="arm",
            description="",
            feature_schema={},
            policy_config={"policy": {}, "clare": clare},
        )
        dataset = {"sha256": "ab", "format": "hdf5", "filename": "d.hdf5", "tasks": ["push"], "fps": 20}
        dataset |= {"num_episodes": 2, "num_frames": 40, "size_bytes": 10, "artifact_key": "ab"}
        _insert(connection, "datasets", id=1, policy_id=1, status="ready", **dataset)
        stage = {"status": "running", "progress": {}, "hyperparameters": {"gamma": 1.0}, "timings": {}}
        _insert(connection, "stages", id=1, policy_id=1, index=1, dataset_id=1, **stage)
        lease = sa.table("policy_leases", *map(sa.column, ("policy_id", "owner", "stage_id", "expires_at")))
        connection.execute(sa.insert(lease).values(policy_id=1, owner="w1", stage_id=1, expires_at=123.5))
        job = {"kind": "evaluation", "status": "running", "params": {}, "progress": {}}
        _insert(connection, "jobs", id=4, policy_id=1, owner="w2", lease_expires_at=456.5, **job)
    engine.dispose()

    migrate.upgrade(url)
    assert _rows(url, "SELECT id, sha256, num_frames FROM datasets") == [(1, "ab", 40)]
    assert sorted(_rows(url, "SELECT name, owner, expires_at FROM leases")) == [
        ("job:4", "w2", 456.5),
        ("policy:1", "w1", 123.5),
    ]
    ((config,),) = _rows(url, "SELECT config FROM stages")
    assert (json.loads(config) if isinstance(config, str) else config) == {**clare, "gamma": 1.0}
    assert _rows(url, "SELECT id, status FROM jobs") == [(4, "running")]

    migrate.downgrade(url, "0009")
    assert _rows(url, "SELECT policy_id, owner, expires_at FROM policy_leases") == [(1, "w1", 123.5)]
    assert _rows(url, "SELECT id, owner, lease_expires_at FROM jobs") == [(4, "w2", 456.5)]
    assert _rows(url, "SELECT id, status FROM datasets") == [(1, "ready")]


def test_sqlite_migrations_carry_the_data(settings: Settings) -> None:
    _carry(settings.database_url)


@pytest.mark.postgres
def test_postgres_migrations_carry_the_data(postgres_url: str) -> None:
    _carry(postgres_url)
