"""Shared pieces of the worker tests: teaching stages through the API, worker processes, and the check
that the registry's rows say exactly what the stored checkpoints hold.

Holds helpers only; the tests live in the other test_worker_* files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from safetensors.torch import load_file
from sqlalchemy import func, select

from clare.continual import ClareConfig, load_version
from clare.data import FeatureSchema
from service.core.config import Settings
from service.registry.models import Adapter, Discriminator, Policy, Stage, StageZScore
from service.registry.session import session_scope
from service.store import materialize
from tests.test_service_support import STATE_SCHEMA, Api, episodes, hdf5_file

# A few dozen steps: each stage takes seconds on a shared CPU.
QUICK = {"adapter_steps": 12, "discriminator_steps": 12, "adapter_batch": 8, "discriminator_batch": 16}


def upload_task(
    api: Api, policy: str, task: str, seed: int, directory: Path, schema: FeatureSchema = STATE_SCHEMA
) -> int:
    directory.mkdir(parents=True, exist_ok=True)
    dataset = episodes(schema, count=2, length=20, task=task, seed=seed)
    response = api.upload(policy, hdf5_file(dataset, directory))
    assert response.status_code == 201, response.text
    return int(response.json()["id"])


def submit_stage(api: Api, policy: str, dataset_id: int, **hyperparameters: Any) -> dict[str, Any]:
    body = {"dataset_id": dataset_id, "hyperparameters": {**QUICK, **hyperparameters}}
    response = api.request("POST", f"/v1/policies/{policy}/stages", role="operator", json=body)
    assert response.status_code == 202, response.text
    return response.json()


def stage_row(api: Api, policy: str, n: int) -> dict[str, Any]:
    response = api.request("GET", f"/v1/policies/{policy}/stages/{n}", role="viewer")
    assert response.status_code == 200, response.text
    return response.json()


def wait_for(condition: Callable[[], Any], timeout_s: float, what: str, log: Path | None = None) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.2)
    tail = log.read_text()[-3000:] if log is not None and log.exists() else ""
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}\n{tail}")


def act(api: Api, policy: str, seed: int = 3) -> dict[str, Any]:
    body = {"observation": {"observation.state": [0.1, -0.2, 0.3, 0.0]}, "task": "task 0", "seed": seed}
    response = api.request("POST", f"/v1/policies/{policy}/act", role="robot", json=body)
    assert response.status_code == 200, response.text
    return response.json()


def check_registry_matches_checkpoints(settings: Settings, store: Any, policy_name: str) -> int:
    """Every ready stage's adapters, discriminators (statistics, links, auxiliary) and z-scores in the
    registry agree with its stored manifest and tensors, with no row too many; returns the version."""
    cache = settings.data_dir / "check-cache"
    with session_scope(settings.database_url) as session:
        policy = session.scalars(select(Policy).where(Policy.name == policy_name)).one()
        stages = session.scalars(
            select(Stage).where(Stage.policy_id == policy.id, Stage.status == "ready").order_by(Stage.index)
        ).all()
        assert [s.index for s in stages] == list(range(1, policy.current_version + 1))
        adapters = {
            (a.layer, a.index): a
            for a in session.scalars(select(Adapter).where(Adapter.policy_id == policy.id))
        }
        discriminators = {
            (d.layer, d.stage_id): d
            for d in session.scalars(select(Discriminator).where(Discriminator.policy_id == policy.id))
        }
        adapter_by_id = {a.id: a for a in adapters.values()}
        stage_dirs, expected_adapters, expected_discriminators, expected_zscores = [], 0, 0, 0
        for stage in stages:
            assert stage.artifact_key and stage.record is not None
            directory = materialize(store, stage.artifact_key, cache)
            stage_dirs.append(directory)
            manifest = json.loads((directory / "manifest.json").read_text())
            tensors = load_file(str(directory / "stage.safetensors"))
            assert manifest["stage"] == stage.index == stage.record["stage"]
            for name, layer in manifest["layers"].items():
                key = name.replace(".", "__")
                row = discriminators[(name, stage.id)]
                linked = adapter_by_id[row.adapter_id]
                assert (linked.layer, linked.index) == (name, layer["link"])
                assert row.auxiliary == (not layer["expanded"])
                prefix = f"layers.{key}.discriminators.{stage.index - 1}."
                assert row.running_mean == float(tensors[prefix + "error_mean"])
                assert row.running_std == float(tensors[prefix + "error_std"])
                ratio = ClareConfig.from_dict(manifest["config"]).std_floor_ratio
                floored = max(row.running_std, ratio * row.running_mean, 1e-6)
                assert row.effective_std == pytest.approx(floored, rel=1e-6)
                if layer["expanded"]:
                    expected_adapters += 1
                    assert adapters[(name, layer["link"])].stage_id == stage.id
                    assert any(k.startswith(f"layers.{key}.adapters.{layer['link']}.") for k in tensors)
                expected_discriminators += 1
                expected_zscores += stage.index - 1
            count = session.scalar(select(func.count()).where(StageZScore.stage_id == stage.id))
            assert count == sum(len(layer["z_scores"]) for layer in stage.record["layers"])
        assert len(adapters) == expected_adapters
        assert len(discriminators) == expected_discriminators
        total_z = session.scalar(
            select(func.count()).select_from(StageZScore).join(Stage).where(Stage.policy_id == policy.id)
        )
        assert total_z == expected_zscores
        base = materialize(store, policy.base_artifact, cache)
        version = policy.current_version
    model = load_version(base, stage_dirs)
    assert model.num_stages == version
    return version


def start_worker(env: dict[str, str], log: Path, name: str | None = None) -> subprocess.Popen[bytes]:
    """A real worker process (solo pool), in its own process group so a test can SIGKILL all of it;
    ``name`` is its Celery node name (``--hostname``)."""
    command = [sys.executable, "-m", "celery", "-A", "worker.app", "worker", "--pool=solo", "--loglevel=INFO"]
    return subprocess.Popen(
        command + ([f"--hostname={name}"] if name else []),
        env=env,
        stdout=log.open("ab"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def stop_worker(process: subprocess.Popen[bytes], sig: int = signal.SIGTERM) -> None:
    if process.poll() is None:
        os.killpg(process.pid, sig)
    try:
        process.wait(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()


def worker_env(settings: Settings, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLARE_") or k.startswith("CLARE_TEST_")}
    env.update(
        CLARE_DATA_DIR=str(settings.data_dir),
        CLARE_DATABASE_URL=settings.database_url,
        CLARE_BROKER_URL=settings.broker_url,
        CLARE_RESULT_BACKEND=settings.result_backend,
        CLARE_STAGE_LEASE_S=str(settings.stage_lease_s),
        CLARE_STAGE_CHECKPOINT_S=str(settings.stage_checkpoint_s),
        OMP_NUM_THREADS="1",
        **extra,
    )
    return env
