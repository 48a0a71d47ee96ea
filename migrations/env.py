"""Alembic environment: the URL comes from the config that ``service.registry.migrate`` builds."""

from __future__ import annotations

from alembic import context

from service.registry import models  # noqa: F401  (registers every table on Base.metadata)
from service.registry.models import Base
from service.registry.session import make_engine

config = context.config
target_metadata = Base.metadata


def run_migrations_offline() -> None:
    context.configure(
        url=config.get_main_option("sqlalchemy.url"),
        target_metadata=target_metadata,
        literal_binds=True,
        render_as_batch=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    url = config.get_main_option("sqlalchemy.url")
    assert url is not None
    engine = make_engine(url)
    with engine.connect() as connection:
        if connection.dialect.name == "sqlite":
            # A batch operation on SQLite copies the table, drops the old one and renames the copy;
            # with foreign keys enforced, dropping a table other rows refer to fails. The pragma only
            # takes outside a transaction, so before the migrations begin one.
            connection.exec_driver_sql("PRAGMA foreign_keys=OFF")
            connection.commit()
        context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
        with context.begin_transaction():
            context.run_migrations()
    engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
