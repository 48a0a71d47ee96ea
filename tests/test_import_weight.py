"""The API process imports no model code: ``clare serve`` imports ``service.app`` before it answers
anything but /healthz, and torch alone took most of that import (issue 25: the API up in under 3 s).
Torch loads once a policy does (act, exports, checkpoint imports), the readers' format libraries once
a dataset file is read.

Each check runs in a fresh interpreter: this test session has long imported all of them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Model code and the dataset readers' format libraries
HEAVY = ("torch", "safetensors", "pyarrow", "h5py")


def modules_loaded_by(statement: str) -> list[str]:
    """Which of HEAVY are in sys.modules after ``statement`` runs in a fresh interpreter."""
    probe = f"import json, sys\n{statement}\nprint(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    path = os.pathsep.join([str(ROOT), str(ROOT / "client"), os.environ.get("PYTHONPATH", "")])
    done = subprocess.run(
        [sys.executable, "-c", probe],
        env={**os.environ, "PYTHONPATH": path},
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "statement",
    [
        "import service.app",
        # what the API's modules name from the libraries' packages, which load their names on first use
        "from clare.continual import ClareConfig, CheckpointError, StageRecord, NOVELTY_Z",
        "from clare.data import DatasetError, FeatureSchema, EpisodeDataset",
        "from clare.policy import PolicyConfig",
    ],
)
def test_the_api_imports_no_model_code_nor_format_library(statement: str) -> None:
    assert modules_loaded_by(statement) == []


def test_the_probe_sees_what_a_model_import_loads() -> None:
    """The check above would pass on a probe that never saw anything."""
    assert modules_loaded_by("from clare.data import load_dataset\nimport clare.continual.checkpoint") == [
        "torch",
        "safetensors",
        "pyarrow",
        "h5py",
    ]
