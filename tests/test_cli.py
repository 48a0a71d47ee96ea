from __future__ import annotations

import subprocess
import sys

from typer.testing import CliRunner

from clare_cli import app
from service.core.config import Settings
from service.registry import migrate

runner = CliRunner()


def test_help_lists_the_command_groups() -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "db" in result.output
    assert "demo" in result.output


def test_installed_entry_point_runs() -> None:
    completed = subprocess.run(
        [sys.executable, "-c", "from clare_cli import app; app()", "--help"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert completed.returncode == 0, completed.stderr
    assert "Usage" in completed.stdout


def test_db_upgrade_then_downgrade_through_the_cli(settings: Settings) -> None:
    result = runner.invoke(app, ["db", "upgrade"])
    assert result.exit_code == 0, result.output
    head = migrate.head_revision(settings.database_url)
    assert f"database at revision {head}" in result.output

    result = runner.invoke(app, ["db", "current"])
    assert f"current: {head}" in result.output

    result = runner.invoke(app, ["db", "downgrade", "base"])
    assert result.exit_code == 0, result.output
    assert migrate.current_revision(settings.database_url) is None
