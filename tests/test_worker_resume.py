"""Training checkpoints: a stage interrupted mid-training and resumed from its last saved state ends
exactly where an uninterrupted run ends; the worker keeps that state in the store for the next worker,
and a worker killed inside a save, or after publishing but before deleting its last checkpoint, leaves
no blob behind once the next worker has run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from clare.continual import ClareConfig, ClarePolicy, run_stage
from clare.policy import FlowMatchingPolicy, PolicyConfig
from service.registry.models import Stage
from service.registry.session import session_scope
from tests.servers import orphaned_blobs
from tests.test_service_support import STATE_SCHEMA, TINY, Api, episodes
from tests.test_service_support import api_fixture as api_fixture  # noqa: F401  (fixture)
from tests.test_worker_support import check_registry_matches_checkpoints, stage_row, submit_stage, upload_task
from worker import pipeline
from worker.checkpoints import StoredCheckpoint
from worker.pipeline import run_stage_job
from worker.recovery import drop_finished_strays

STEPS = 16


class Memory:
    """A TrainingCheckpoint in memory that saves every ``every`` steps."""

    def __init__(self, every: int, state: dict[str, Any] | None = None) -> None:
        self.every = every
        self.state = state
        self.saved_at: list[int] = []

    def due(self, step: int) -> bool:
        return step % self.every == 0

    def save(self, state: dict[str, Any]) -> None:
        self.state = state
        self.saved_at.append(state["step"])

    def load(self) -> dict[str, Any] | None:
        return self.state


class Crash(Exception):
    pass


def _model() -> ClarePolicy:
    torch.manual_seed(0)
    base = FlowMatchingPolicy(PolicyConfig.preset("tiny", STATE_SCHEMA, **TINY))
    return ClarePolicy(base, ClareConfig(adapter_steps=STEPS, discriminator_steps=4, adapter_batch=8))


def _stage_tensors(model: ClarePolicy) -> dict[str, torch.Tensor]:
    return {
        k: v.clone() for k, v in model.state_dict().items() if ".adapters." in k or ".discriminators." in k
    }


def test_an_interrupted_stage_resumes_from_its_checkpoint_bit_for_bit() -> None:
    data = episodes(STATE_SCHEMA, count=2, length=20, task="task 0")
    reference = _model()
    run_stage(reference, data)

    def crash_at(step: int):  # type: ignore[no-untyped-def]
        def progress(phase: str, at: int, total: int, loss: float) -> None:
            if phase == "adapters" and at == step:
                raise Crash

        return progress

    checkpoint = Memory(every=5)
    interrupted = _model()
    with pytest.raises(Crash):
        run_stage(interrupted, data, progress=crash_at(13), checkpoint=checkpoint)
    assert interrupted.num_stages == 0 and checkpoint.saved_at == [5, 10]

    resumed, steps = _model(), []
    record = run_stage(
        resumed,
        data,
        progress=lambda phase, at, total, loss: steps.append(at) if phase == "adapters" else None,
        checkpoint=checkpoint,
    )
    assert steps[0] == 11 and steps[-1] == STEPS  # continued after the last save, not from 1
    expected, got = _stage_tensors(reference), _stage_tensors(resumed)
    assert expected.keys() == got.keys() and expected
    for key in expected:
        assert torch.equal(expected[key], got[key]), key
    assert record.stage == 1

    # A state saved under other training settings is not resumed: the stage starts over.
    other, steps = _model(), []
    config = other.config.replace(adapter_lr=other.config.adapter_lr * 2)
    run_stage(
        other,
        data,
        config,
        progress=lambda phase, at, total, loss: steps.append(at) if phase == "adapters" else None,
        checkpoint=Memory(every=100, state=checkpoint.state),
    )
    assert steps[0] == 1


class WorkerDeath(BaseException):
    """What the job sees of a SIGKILL: it stops mid-step, nothing of it is cleaned up."""


def test_the_worker_resumes_a_lost_stage_from_its_stored_checkpoint(
    api: Api, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    settings = api.settings.model_copy(update={"stage_checkpoint_s": 0.01})
    for name in ("arm", "twin"):
        api.create_policy(name)
        dataset = upload_task(api, name, "task 0", 0, tmp_path / name)
        submit_stage(api, name, dataset, adapter_steps=30)
    reference = run_stage_job(2, settings, store=api.store)  # the twin, never interrupted
    assert reference.finished == {2: "ready"}

    real_run_stage = pipeline.run_stage
    saved: list[tuple[str, int]] = []  # (blob, step) of every checkpoint the dying attempt saved

    def dies_mid_training(model, data, config, progress, checkpoint):  # type: ignore[no-untyped-def]
        save = checkpoint.save

        def recorded_save(state: dict[str, Any]) -> None:
            save(state)
            saved.append((checkpoint.key, state["step"]))

        def report(phase: str, step: int, total: int, loss: float) -> None:
            progress(phase, step, total, loss)
            if phase == "adapters" and step == 20:
                raise WorkerDeath

        checkpoint.save = recorded_save
        return real_run_stage(model, data, config, progress=report, checkpoint=checkpoint)

    monkeypatch.setattr(pipeline, "run_stage", dies_mid_training)
    with pytest.raises(WorkerDeath):
        run_stage_job(1, settings, store=api.store)
    monkeypatch.setattr(pipeline, "run_stage", real_run_stage)
    newest, step = saved[-1]
    with session_scope(settings.database_url) as session:
        stage = session.get(Stage, 1)
        assert stage.status == "running" and stage.resume_artifact == newest
    assert len(saved) > 1 and all(not api.store.exists(key) for key, _ in saved[:-1])  # only the newest kept

    assert run_stage_job(1, settings, store=api.store).finished == {1: "ready"}
    resumed, twin = stage_row(api, "arm", 1), stage_row(api, "twin", 1)
    assert resumed["timings"]["attempt"] == 2 and resumed["timings"]["resumed_after_step"] == step < 20
    # Resumed after a death, the stage is the very stage an uninterrupted run learns.
    assert resumed["artifact_key"] == twin["artifact_key"]
    assert resumed["record"]["adapter_loss"] == twin["record"]["adapter_loss"]
    with session_scope(settings.database_url) as session:
        assert session.get(Stage, 1).resume_artifact is None
    assert not api.store.exists(newest)
    assert check_registry_matches_checkpoints(settings, api.store, "arm") == 1


class DiesInsideASave:
    """The worker's store, with a SIGKILL (``WorkerDeath``) inside the second checkpoint save: just after
    its blob is written (``after_write``), or once the row points at it, before the checkpoint it
    replaced is deleted (``before_delete``)."""

    def __init__(self, store: Any, where: str) -> None:
        self.store = store
        self.where = where
        self.puts = 0

    def put_bytes(self, data: bytes) -> str:
        key = self.store.put_bytes(data)
        self.puts += 1
        if self.where == "after_write" and self.puts == 2:
            raise WorkerDeath
        return key

    def delete(self, key: str) -> None:
        if self.where == "before_delete":
            raise WorkerDeath
        self.store.delete(key)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.store, name)


@pytest.mark.parametrize("where", ["after_write", "before_delete"])
def test_a_worker_killed_inside_a_checkpoint_save_strands_no_blob(api: Api, where: str) -> None:
    settings = api.settings.model_copy(update={"stage_checkpoint_s": 0.0})
    api.create_policy("arm")
    dataset = upload_task(api, "arm", "task 0", 0, settings.data_dir / "upload")
    submit_stage(api, "arm", dataset, adapter_steps=30)
    dying = DiesInsideASave(api.store, where)
    with pytest.raises(WorkerDeath):
        run_stage_job(1, settings, store=dying)
    assert dying.puts == 2
    with session_scope(settings.database_url) as session:
        stage = session.get(Stage, 1)
        assert stage.status == "running" and stage.stray_artifact is not None

    assert run_stage_job(1, settings, store=api.store).finished == {1: "ready"}
    assert stage_row(api, "arm", 1)["timings"]["resumed_after_step"] > 0
    with session_scope(settings.database_url) as session:
        stage = session.get(Stage, 1)
        assert (stage.resume_artifact, stage.stray_artifact) == (None, None)
    assert orphaned_blobs(settings, api.store) == set()
    assert check_registry_matches_checkpoints(settings, api.store, "arm") == 1


def test_a_worker_killed_between_publishing_and_deleting_the_last_checkpoint_strands_no_blob(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    settings = api.settings.model_copy(update={"stage_checkpoint_s": 0.0})
    api.create_policy("arm")
    dataset = upload_task(api, "arm", "task 0", 0, settings.data_dir / "upload")
    submit_stage(api, "arm", dataset, adapter_steps=30)

    def dies(self: StoredCheckpoint) -> None:
        raise WorkerDeath

    monkeypatch.setattr(StoredCheckpoint, "discard", dies)
    with pytest.raises(WorkerDeath):
        run_stage_job(1, settings, store=api.store)
    with session_scope(settings.database_url) as session:
        stage = session.get(Stage, 1)
        assert (stage.status, stage.resume_artifact) == ("ready", None) and stage.stray_artifact
    assert orphaned_blobs(settings, api.store) == {stage.stray_artifact}

    assert drop_finished_strays(settings, api.store) == [1]  # what the next worker's start-up sweep runs
    assert orphaned_blobs(settings, api.store) == set()
    with session_scope(settings.database_url) as session:
        assert session.get(Stage, 1).stray_artifact is None
    assert drop_finished_strays(settings, api.store) == []
