"""Alembic upgrade and downgrade on SQLite and PostgreSQL, and the migrated schema matches the models."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import create_engine, inspect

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
