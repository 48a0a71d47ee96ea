"""What long-running commands print and write when nobody watches a terminal: a few progress lines,
not one per bar update; help without ``<bool>``; outputs readable like any other file."""

from __future__ import annotations

import io
import os
import stat
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from clare.data.frames import ActionChunkFrames
from clare.data.hdf5 import write_hdf5
from clare.data.lerobot import write_lerobot
from clare.policy.training import TrainConfig, Trainer
from clare.progress import LogBar, progress_bar
from clare_cli import app
from tests.test_policy import make_dataset, make_policy


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_gets_a_line_every_few_seconds_not_one_per_update() -> None:
    stream = io.StringIO()
    with progress_bar(total=10_000, desc="steps", stream=stream) as bar:
        assert isinstance(bar, LogBar)
        for _ in range(10_000):
            bar.update(1)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("steps: 10000/10000 it")

    chatty = io.StringIO()
    bar = LogBar(range(3), desc="episodes", stream=chatty, log_every_s=0.0)
    assert list(bar) == [0, 1, 2]
    assert len(chatty.getvalue().splitlines()) == 4  # one per item at 0 s, and the closing line

    quiet = io.StringIO()
    list(progress_bar(range(5), disable=True, stream=quiet))
    assert quiet.getvalue() == ""
    assert not isinstance(progress_bar(total=1, stream=_Terminal()), LogBar)


def test_pretraining_logs_a_few_lines_when_stderr_is_not_a_terminal(
    capsys: pytest.CaptureFixture[str],
) -> None:
    torch.set_num_threads(1)
    dataset = make_dataset(episodes=2, length=20)
    policy = make_policy(dataset)
    trainer = Trainer(
        policy, ActionChunkFrames(dataset, policy.config.chunk_size), TrainConfig(steps=40, batch_size=4)
    )
    trainer.run(progress=True)
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("pretrain")]
    assert 1 <= len(lines) <= 3, lines
    assert "40/40" in lines[-1]


def test_no_help_shows_bool_metavars() -> None:
    runner = CliRunner()
    commands = [[], ["demo"], ["serve"], ["worker"], ["pretrain"], ["db"], ["keys"], ["bench"]]
    commands += [["bench", name] for name in ("run", "demos", "report")]
    for command in commands:
        result = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "160"})
        assert result.exit_code == 0, (command, result.output)
        assert "<bool>" not in result.output and "BOOLEAN" not in result.output, command


def test_outputs_are_as_readable_as_any_other_file(tmp_path: Path) -> None:
    previous = os.umask(0o022)
    try:
        dataset = make_dataset({"front": (8, 8)}, episodes=1, length=5)
        outputs = [write_lerobot(dataset, tmp_path / "lerobot"), tmp_path / "demo.hdf5"]
        write_hdf5(dataset, outputs[1])
        make_policy(make_dataset(episodes=1, length=5)).save_pretrained(tmp_path / "policy")
        outputs += list((tmp_path / "policy").iterdir())
        outputs += list((tmp_path / "lerobot").rglob("*"))
        for path in outputs:
            mode = stat.S_IMODE(path.stat().st_mode)
            assert mode == (0o755 if path.is_dir() else 0o644), (path, oct(mode))
    finally:
        os.umask(previous)
