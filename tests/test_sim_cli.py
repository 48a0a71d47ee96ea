"""``clare bench demos``: scripted demonstrations written as a LeRobot v3 dataset that reads back."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from clare.sim.tasks import feature_schema, get_task
from clare_cli import app
from tests.conftest import require


@pytest.mark.sim
def test_demos_command_writes_a_lerobot_dataset(tmp_path: Path) -> None:
    require(importlib.util.find_spec("metaworld") is not None, "metaworld is not installed (the sim extra)")
    from clare.data.lerobot import read_lerobot

    out = tmp_path / "demos"
    args = ["bench", "demos", "--task", "button-press-topdown", "--episodes", "2", "--obs", "state"]
    result = CliRunner().invoke(app, [*args, "--out", str(out)])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["episodes"] == 2
    assert (out / "meta" / "info.json").is_file()
    dataset = read_lerobot(out)
    assert dataset.schema == feature_schema("state")
    assert dataset.tasks == [get_task("button-press-topdown").instruction]
    assert dataset.num_frames == summary["frames"]
    assert all(np.isfinite(e.action).all() for e in dataset.episodes)


def test_demos_command_rejects_bad_arguments(tmp_path: Path) -> None:
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "file").write_text("x")
    runner = CliRunner()
    busy = runner.invoke(app, ["bench", "demos", "--task", "reach", "--out", str(taken)])
    assert busy.exit_code == 1 and "not an empty directory" in busy.output
    unknown = runner.invoke(app, ["bench", "demos", "--task", "hamer", "--out", str(tmp_path / "a")])
    assert unknown.exit_code == 1 and "did you mean hammer" in unknown.output
    camera = runner.invoke(
        app,
        ["bench", "demos", "--task", "reach", "--obs", "rgb", "--cameras", "x", "--out", str(tmp_path / "b")],
    )
    assert camera.exit_code == 1 and "unknown camera" in camera.output
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
