"""Shared fixtures. Tests that need a real server take one of the fixtures below; without the
server they skip with the reason, except under CI (CI=true), where a missing server is a failure."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy.orm import Session

from service.core.config import Settings, get_settings

UNDER_CI = os.environ.get("CI", "").lower() == "true"
POSTGRES_URL = os.environ.get("CLARE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
REDIS_URL = os.environ.get("CLARE_TEST_REDIS_URL", "redis://127.0.0.1:6379/15")


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """One torch thread for the test (as the benchmarks and workers run), the caller's count after."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def require(available: bool, reason: str) -> None:
    """Skip when a needed resource is missing; fail instead under CI, where everything must run."""
    if available:
        return
    if UNDER_CI:
        pytest.fail(f"{reason} (CI=true: required resources may not be skipped)")
    pytest.skip(reason)


@pytest.fixture
def settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Settings]:
    """Embedded settings confined to a temporary directory."""
    for name in list(os.environ):
        if name.startswith("CLARE_") and not name.startswith("CLARE_TEST_"):
            monkeypatch.delenv(name)
    monkeypatch.setenv("CLARE_DATA_DIR", str(tmp_path / "clare"))
    get_settings.cache_clear()
    settings = get_settings()
    settings.ensure_dirs()
    yield settings
    get_settings.cache_clear()


@pytest.fixture
def postgres_url() -> Iterator[str]:
    """A fresh, empty PostgreSQL database for one test, dropped afterwards."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    admin_url = make_url(POSTGRES_URL)
    try:
        admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
        with admin.connect() as connection:
            connection.execute(text("SELECT 1"))
    except Exception as error:  # noqa: BLE001 - any connection failure means "no server"
        require(False, f"PostgreSQL not reachable at {admin_url.render_as_string()}: {error}")
    name = f"clare_test_{uuid.uuid4().hex[:12]}"
    with admin.connect() as connection:
        connection.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield admin_url.set(database=name).render_as_string(hide_password=False)
    finally:
        from service.registry.session import engine_for

        engine_for.cache_clear()
        with admin.connect() as connection:
            connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def session(request: pytest.FixtureRequest, settings: Settings) -> Iterator[Session]:
    """A session on a migrated registry: each test that takes it runs on SQLite and on PostgreSQL."""
    from service.registry import migrate
    from service.registry.session import make_engine

    url = request.getfixturevalue("postgres_url") if request.param == "postgres" else settings.database_url
    migrate.upgrade(url)
    engine = make_engine(url)
    with Session(engine) as session:
        yield session
    engine.dispose()


@pytest.fixture
def redis_url() -> str:
    """The URL of a reachable Redis server (database 15 unless CLARE_TEST_REDIS_URL says otherwise)."""
    import redis

    try:
        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2).ping()
    except Exception as error:  # noqa: BLE001
        require(False, f"Redis not reachable at {REDIS_URL}: {error}")
    return REDIS_URL


RESOURCE_MARKERS = ("postgres", "redis", "celery", "sim", "browser")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]):  # type: ignore[no-untyped-def]
    """Under CI a test that needs a server or the simulator may not skip, whatever skipped it."""
    outcome = yield
    report = outcome.get_result()
    if UNDER_CI and report.skipped and any(item.get_closest_marker(m) for m in RESOURCE_MARKERS):
        report.outcome = "failed"
        report.longrepr = f"skipped under CI=true, which needs every {RESOURCE_MARKERS} test to run"
