from __future__ import annotations

from pathlib import Path

import pytest

from service.core.config import Settings, get_settings


def test_embedded_defaults_live_under_the_data_dir(settings: Settings, tmp_path: Path) -> None:
    data_dir = tmp_path / "clare"
    assert settings.database_url == f"sqlite:///{data_dir / 'registry.db'}"
    assert settings.broker_url == f"sqla+sqlite:///{data_dir / 'broker.db'}"
    assert settings.result_backend == f"db+sqlite:///{data_dir / 'results.db'}"
    assert settings.artifact_root == data_dir / "artifacts"
    assert settings.is_embedded
    assert settings.artifact_root.is_dir()


def test_environment_overrides_every_default(settings: Settings, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CLARE_DATABASE_URL", "postgresql+psycopg://u@db/clare")
    monkeypatch.setenv("CLARE_BROKER_URL", "redis://cache:6379/0")
    monkeypatch.setenv("CLARE_RESULT_BACKEND", "redis://cache:6379/1")
    monkeypatch.setenv("CLARE_ARTIFACT_ROOT", "/srv/artifacts")
    monkeypatch.setenv("CLARE_LOG_LEVEL", "DEBUG")
    get_settings.cache_clear()
    overridden = get_settings()
    assert overridden.database_url == "postgresql+psycopg://u@db/clare"
    assert overridden.broker_url == "redis://cache:6379/0"
    assert overridden.result_backend == "redis://cache:6379/1"
    assert overridden.artifact_root == Path("/srv/artifacts")
    assert overridden.log_level == "DEBUG"
    assert not overridden.is_embedded


def test_an_invalid_log_level_is_rejected_with_its_name(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CLARE_LOG_LEVEL", "LOUD")
    with pytest.raises(ValueError, match="log_level"):
        Settings()
