"""A benchmark run's saved state after each stage, so an interrupted run continues where it stopped.

``DIR/stage-K/`` holds what the method learned in stages 1..K (``method.save_state``), the torch
random-number state at that point, and the results recorded so far; ``DIR/run.json`` the
configuration the state belongs to. A stage directory is written beside its final name and renamed
into place, so a run killed mid-save leaves the previous stage's state intact; older stages' states
are removed once the newer one is in place.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from clare.baselines.base import ContinualMethod
from clare.data.episodes import EpisodeDataset

RUN_FILE = "run.json"
RECORD_FILE = "record.json"
RNG_FILE = "rng.pt"
METHOD_DIR = "method"
PREFIX = "stage-"


class RunState:
    """The state directory of one run, bound to that run's configuration (``fingerprint``)."""

    def __init__(self, directory: Path, fingerprint: dict[str, Any]) -> None:
        self.directory = Path(directory)
        self.fingerprint = json.loads(json.dumps(fingerprint))
        run_file = self.directory / RUN_FILE
        if run_file.is_file():
            saved = json.loads(run_file.read_text())
            differs = sorted(
                k for k in set(saved) | set(self.fingerprint) if saved.get(k) != self.fingerprint.get(k)
            )
            if differs:
                raise ValueError(
                    f"{self.directory} holds the state of a run with other settings ({', '.join(differs)}); "
                    "rerun with the same settings to continue it, or remove it to start over"
                )

    def last_stage(self) -> int | None:
        """The newest stage whose state is complete, or None."""
        if not self.directory.is_dir():
            return None
        stages = [
            int(path.name[len(PREFIX) :])
            for path in self.directory.iterdir()
            if path.is_dir()
            and path.name.startswith(PREFIX)
            and path.name[len(PREFIX) :].isdigit()
            and (path / RECORD_FILE).is_file()
        ]
        return max(stages) if stages else None

    def save(self, stage: int, method: ContinualMethod, record: dict[str, Any]) -> Path:
        self.directory.mkdir(parents=True, exist_ok=True)
        (self.directory / RUN_FILE).write_text(json.dumps(self.fingerprint, indent=2))
        target = self.directory / f"{PREFIX}{stage}"
        staging = self.directory / f".{PREFIX}{stage}.partial"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        method.save_state(staging / METHOD_DIR)
        rng: dict[str, Any] = {"torch": torch.get_rng_state()}
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            rng["cuda"] = torch.cuda.get_rng_state_all()
        torch.save(rng, staging / RNG_FILE)
        (staging / RECORD_FILE).write_text(json.dumps(record))
        shutil.rmtree(target, ignore_errors=True)
        staging.rename(target)
        for path in self.directory.iterdir():
            if path.is_dir() and path.name.startswith(PREFIX) and path != target:
                shutil.rmtree(path, ignore_errors=True)
        return target

    def load(self, stage: int, method: ContinualMethod, datasets: Sequence[EpisodeDataset]) -> dict[str, Any]:
        """Put ``method`` and torch's random numbers where stage ``stage`` left them; the record state."""
        source = self.directory / f"{PREFIX}{stage}"
        method.load_state(source / METHOD_DIR, datasets)
        rng = torch.load(source / RNG_FILE, weights_only=True)
        torch.set_rng_state(rng["torch"])
        if "cuda" in rng:
            torch.cuda.set_rng_state_all(rng["cuda"])
        return json.loads((source / RECORD_FILE).read_text())

    def remove(self) -> None:
        shutil.rmtree(self.directory, ignore_errors=True)
