"""Small promises of the command line, through typer's CliRunner: every pretrain option says what it
does, ``bench demos`` writes LeRobot's split state keys and names its camera as LeRobot's Meta-World
data does, and ``demo`` names its base as the user gave it, never by an absolute path of this machine."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from clare.cli.bench import LEROBOT_CAMERA, parse_state_keys
from clare.data.lerobot import read_lerobot
from clare_cli import app
from clare_cli.demo import REPO_ROOT

runner = CliRunner()
WIDE = {"COLUMNS": "240", "TERM": "dumb"}
ENV = "observation.environment_state"


def _option_line(output: str, option: str) -> str:
    """The help of ``option``: its line and the lines that continue it, up to the next option."""
    text = " ".join(line.strip(" │╭╮╰╯─") for line in output.splitlines())
    return re.search(rf"{option}\b(.*?)(?= --[a-z]|$)", text).group(1)


def test_every_pretrain_option_has_help() -> None:
    result = runner.invoke(app, ["pretrain", "--help"], env=WIDE)
    assert result.exit_code == 0, result.output
    for option, words in (
        ("--batch-size", "action chunks per optimisation step"),
        ("--lr", "peak AdamW learning rate"),
        ("--seed", "seed of the frames each batch draws"),
    ):
        assert words in _option_line(result.output, option), option


def test_state_keys_parse_and_refuse_what_is_not_name_size() -> None:
    assert parse_state_keys("observation.state:4, environment_state:35") == (
        ("observation.state", 4),
        (ENV, 35),
    )
    assert parse_state_keys("") == ()
    for bad in ("observation.state", "observation.state:x", ":4"):
        with pytest.raises(ValueError, match="NAME:SIZE"):
            parse_state_keys(bad)


def _demos(out: Path, *extra: str) -> dict:
    result = runner.invoke(
        app, ["bench", "demos", "--task", "reach", "--episodes", "1", "--out", str(out), *extra], env=WIDE
    )
    assert result.exit_code == 0, result.output
    return json.loads(result.output.strip().splitlines()[-1])


def test_bench_demos_writes_split_state_keys_lerobot_reads_back(tmp_path: Path) -> None:
    whole = _demos(tmp_path / "whole")
    split = _demos(tmp_path / "split", "--state-keys", f"observation.state:4,{ENV}:35")
    assert split["schema"]["state_keys"] == [["observation.state", 4], [ENV, 35]]
    features = json.loads((tmp_path / "split/meta/info.json").read_text())["features"]
    assert features["observation.state"]["shape"] == [4] and features[ENV]["shape"] == [35]
    stats = json.loads((tmp_path / "split/meta/stats.json").read_text())
    assert len(stats["observation.state"]["mean"]) == 4 and len(stats[ENV]["mean"]) == 35

    # Read with the keys, the state is the whole one again; read without, only observation.state.
    full = read_lerobot(tmp_path / "whole")
    both = read_lerobot(tmp_path / "split", state_keys=["observation.state", ENV])
    assert both.schema.state_keys == (("observation.state", 4), (ENV, 35))
    np.testing.assert_array_equal(both.episodes[0].state, full.episodes[0].state)
    hand = read_lerobot(tmp_path / "split")
    assert hand.schema.state_dim == 4 and ENV in hand.ignored
    np.testing.assert_array_equal(hand.episodes[0].state, full.episodes[0].state[:, :4])
    assert whole["schema"] == {"state_dim": 39, "action_dim": 4, "cameras": {}}


def test_bench_demos_refuses_state_keys_that_do_not_add_up(tmp_path: Path) -> None:
    result = runner.invoke(
        app,
        ["bench", "demos", "--task", "reach", "--out", str(tmp_path / "x"), "--state-keys", "state:4,env:30"],
        env=WIDE,
    )
    assert result.exit_code == 1 and "add up to 34, not 39" in result.output
    assert not (tmp_path / "x").exists()


def test_bench_demos_names_its_camera_as_lerobot_meta_world_data_does(tmp_path: Path) -> None:
    assert LEROBOT_CAMERA == "corner2"
    shown = runner.invoke(app, ["bench", "demos", "--help"], env=WIDE).output
    assert "[default: corner2]" in _option_line(shown, "--cameras")
    written = _demos(tmp_path / "rgb", "--obs", "rgb", "--image-size", "16")
    assert list(written["schema"]["cameras"]) == ["corner2"]
    features = json.loads((tmp_path / "rgb/meta/info.json").read_text())["features"]
    assert "observation.images.corner2" in features


def test_demo_names_its_base_without_this_machines_absolute_path(tmp_path: Path) -> None:
    shown = runner.invoke(app, ["demo", "--help"], env=WIDE).output
    line = _option_line(shown, "--base")
    assert "assets/base-tiny-state" in line and str(REPO_ROOT) not in shown
    refused = runner.invoke(
        app, ["demo", "--base", "no-such-base", "--data-dir", str(tmp_path / "d")], env=WIDE
    )
    assert refused.exit_code == 1
    assert "--base no-such-base is not a policy checkpoint" in refused.output
    assert str(Path.cwd()) not in refused.output
