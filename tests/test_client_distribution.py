"""The client is a distribution of its own: ``pip install ./client`` into a clean virtual environment
brings only numpy, httpx, msgpack and websockets (and what they need), and the client's own tests
pass there, against the installed package, with nothing of this checkout on the path.

It installs from the package registries, as CI can; about half a minute."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# What the server needs and a robot must not: none of it may be installed beside the client.
SERVER_DISTRIBUTIONS = {"torch", "sqlalchemy", "fastapi", "starlette", "pydantic", "celery", "clare"}


def _run(command: list[str], cwd: Path, env: dict[str, str]) -> str:
    done = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"{' '.join(command)}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done.stdout


@pytest.mark.slow
def test_the_client_installs_alone_and_passes_its_tests_there(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    venv = tmp_path / "robot"
    base = getattr(sys, "_base_executable", sys.executable)
    _run([base, "-m", "venv", str(venv)], tmp_path, env)
    python = str(venv / "bin" / "python")
    # from a copy, so the build leaves nothing in the checkout
    source = shutil.copytree(
        ROOT / "client", tmp_path / "client", ignore=shutil.ignore_patterns("build", "*.egg-info")
    )
    _run([python, "-m", "pip", "install", "--quiet", f"{source}[test]"], tmp_path, env)

    installed = {
        entry["name"].lower()
        for entry in json.loads(_run([python, "-m", "pip", "list", "--format=json"], tmp_path, env))
    }
    assert {"clare-client", "numpy", "httpx", "msgpack", "websockets"} <= installed
    assert installed.isdisjoint(SERVER_DISTRIBUTIONS), sorted(installed & SERVER_DISTRIBUTIONS)

    tests = source / "tests"
    where = _run([python, "-c", "import clare_client; print(clare_client.__file__)"], tests, env)
    assert Path(where.strip()).is_relative_to(venv), where  # the installed package, not the checkout's
    _run([python, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--import-mode=importlib", "."], tests, env)
