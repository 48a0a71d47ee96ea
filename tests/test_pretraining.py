"""Pre-training jobs through the API: a base for a robot whose features match no base, trained by the
worker from uploaded datasets with progress, then a policy at version 0 that learns stages."""

from __future__ import annotations

import tarfile
import time
from pathlib import Path

import pytest
from sqlalchemy import select, update

from clare.data import FeatureSchema
from clare.policy.training import Trainer
from service.registry import jobs, leases
from service.registry.jobs import JobKind
from service.registry.models import Job, Lease, Policy
from service.registry.session import session_scope
from tests.pretraining_support import ENV, new_robot_dataset
from tests.test_service_support import TINY, Api, api_fixture  # noqa: F401  (fixture)
from worker.pretraining import run_dir_of, run_pretraining_job
from worker.recovery import orphaned_jobs

FORM = {"name": "arm-7", "preset": "tiny", "steps": "6", "batch_size": "8", "checkpoint_every": "3"}
FORM_TINY = {**FORM, "overrides": __import__("json").dumps(TINY)}


def _archive(directory: Path) -> Path:
    path = directory.with_suffix(".tar.gz")
    with tarfile.open(path, "w:gz") as tar:
        tar.add(directory, arcname=directory.name)
    return path


@pytest.fixture
def archives(tmp_path: Path) -> list[Path]:
    return [_archive(new_robot_dataset(tmp_path / f"data-{i}", seed=i)) for i in range(2)]


def _start(api: Api, paths: list[Path], role: str = "admin", **form: str) -> object:
    handles = [path.open("rb") for path in paths]
    try:
        files = [("files", (path.name, handle)) for path, handle in zip(paths, handles, strict=True)]
        return api.request("POST", "/v1/pretraining", role=role, data={**FORM_TINY, **form}, files=files)
    finally:
        for handle in handles:
            handle.close()


def test_a_pretraining_job_makes_a_new_policy_that_learns(
    api: Api, archives: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    response = _start(api, archives, state_keys=f"observation.state,{ENV}")
    assert response.status_code == 202, response.text
    job = response.json()
    assert job["status"] == "queued" and job["policy"] == "arm-7"
    schema = FeatureSchema.from_dict(job["feature_schema"])
    assert schema.state_keys == (("observation.state", 5), (ENV, 3)) and schema.cameras == {}
    assert [d["ignored_features"] for d in job["datasets"]] == [
        {"observation.images.front": "a camera the policy does not use"}
    ] * 2
    assert api.queue.jobs == [(JobKind.PRETRAINING, job["job_id"])]
    assert api.request("GET", "/v1/policies/arm-7", role="viewer").status_code == 404

    seen: list[tuple[str, int, int]] = []
    real_report, real_step = jobs.report_progress, Trainer.train_step

    def record(session, job_id, progress):  # type: ignore[no-untyped-def]
        seen.append((progress.phase, progress.step, progress.total))
        return real_report(session, job_id, progress)

    def slow_step(self: Trainer) -> float:
        time.sleep(0.05)  # long enough for the monitor to write a step of it
        return real_step(self)

    monkeypatch.setattr(jobs, "report_progress", record)
    monkeypatch.setattr(Trainer, "train_step", slow_step)
    name = run_pretraining_job(job["job_id"], api.settings, store=api.store, progress_interval_s=0.01)
    assert name == "arm-7"
    assert seen[0][0] == "loading" and any(phase == "pretrain" and total == 6 for phase, _, total in seen)
    done = api.request("GET", f"/v1/pretraining/{job['job_id']}", role="viewer").json()
    assert done["status"] == "done" and done["finished_at"] and done["progress"]["phase"] == "done"
    assert not run_dir_of(api.settings, job["job_id"]).exists()

    policy = api.request("GET", "/v1/policies/arm-7", role="viewer").json()
    assert policy["current_version"] == 0 and FeatureSchema.from_dict(policy["feature_schema"]) == schema
    observation = {"observation.state": [0.1] * 5, ENV: [0.0, 0.2, 0.3]}
    acted = api.request(
        "POST", "/v1/policies/arm-7/act", role="robot", json={"observation": observation, "task": "t"}
    )
    assert acted.status_code == 200, acted.text


def test_bad_pretraining_requests_are_refused_and_record_nothing(
    api: Api, archives: list[Path], tmp_path: Path
) -> None:
    text = tmp_path / "notes.txt"
    text.write_text("not a dataset")
    cases = [
        (_start(api, archives, state_keys="observation.state,observation.joints"), 422, "schema_mismatch"),
        (_start(api, archives, overrides="[1]"), 422, "validation_error"),
        (_start(api, archives, overrides='{"no_such_field": 1}'), 422, "invalid_policy_config"),
        (_start(api, archives, steps="0"), 422, "validation_error"),
        (_start(api, archives, name="Bad Name"), 422, "validation_error"),
        (_start(api, [text]), 415, "unsupported_format"),
        (_start(api, archives, role="operator"), 403, "forbidden"),
    ]
    for response, status, code in cases:
        assert response.status_code == status, response.text
        assert response.json()["error"]["code"] == code, response.text
    assert "observation.joints" in cases[0][0].json()["error"]["message"]

    narrower = _archive(new_robot_dataset(tmp_path / "narrower", state_dim=4))
    response = _start(api, [archives[0], narrower])
    assert response.status_code == 422 and "dataset 1" in response.json()["error"]["message"]

    assert _start(api, archives).status_code == 202
    assert _start(api, archives).json()["error"]["code"] == "pretraining_exists"
    api.create_policy("taken")
    assert _start(api, archives, name="taken").json()["error"]["code"] == "policy_exists"
    with session_scope(api.settings.database_url) as session:
        assert len(session.scalars(select(Job)).all()) == 1
        assert session.scalars(select(Policy.name)).all() == ["taken"]


def test_a_pretraining_job_whose_worker_died_resumes_from_its_checkpoint(
    api: Api, archives: list[Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    job_id = _start(api, archives).json()["job_id"]
    real_step = Trainer.train_step

    def dies_at_five(self: Trainer) -> float:
        if self.step == 4:
            raise KeyboardInterrupt  # as good as SIGKILL: nothing below catches it
        return real_step(self)

    monkeypatch.setattr(Trainer, "train_step", dies_at_five)
    with pytest.raises(KeyboardInterrupt):
        run_pretraining_job(job_id, api.settings, store=api.store)
    assert api.request("GET", f"/v1/pretraining/{job_id}", role="viewer").json()["status"] == "running"
    monkeypatch.setattr(Trainer, "train_step", real_step)
    # While the dead worker's lease lasts, a second delivery is refused and the sweep leaves it alone.
    assert run_pretraining_job(job_id, api.settings, store=api.store) is None
    assert orphaned_jobs(api.settings) == []
    with session_scope(api.settings.database_url) as session:
        session.execute(update(Lease).where(Lease.name == leases.job_lease(job_id)).values(expires_at=0.0))
        session.commit()
    assert orphaned_jobs(api.settings) == [(JobKind.PRETRAINING, job_id)]
    resumed: list[int] = []
    real_resume = Trainer.resume.__func__  # type: ignore[attr-defined]

    def spy(cls: type[Trainer], *args: object) -> Trainer:
        trainer = real_resume(cls, *args)
        resumed.append(trainer.step)
        return trainer

    monkeypatch.setattr(Trainer, "resume", classmethod(spy))
    assert run_pretraining_job(job_id, api.settings, store=api.store) == "arm-7"
    assert resumed == [3]
    assert api.request("GET", f"/v1/pretraining/{job_id}", role="viewer").json()["status"] == "done"


def test_a_failed_pretraining_job_says_why_and_creates_nothing(
    api: Api, archives: list[Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    job_id = _start(api, archives).json()["job_id"]

    def broken(self: Trainer) -> float:
        raise RuntimeError("out of memory")

    monkeypatch.setattr(Trainer, "train_step", broken)
    assert run_pretraining_job(job_id, api.settings, store=api.store) is None
    job = api.request("GET", f"/v1/pretraining/{job_id}", role="viewer").json()
    assert job["status"] == "failed" and "out of memory" in job["error"]
    assert api.request("GET", "/v1/policies/arm-7", role="viewer").status_code == 404
    assert (
        api.request("GET", "/v1/pretraining/999", role="viewer").json()["error"]["code"]
        == "unknown_pretraining"
    )


def test_a_worker_that_lost_its_lease_stops_and_records_nothing(
    api: Api, archives: list[Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    job_id = _start(api, archives).json()["job_id"]
    real_step = Trainer.train_step

    def taken_over(self: Trainer) -> float:
        if self.step == 2:  # another worker claimed the job meanwhile
            with session_scope(api.settings.database_url) as session:
                mine = update(Lease).where(Lease.name == leases.job_lease(job_id))
                session.execute(mine.values(owner="elsewhere"))
                session.commit()
        return real_step(self)

    monkeypatch.setattr(Trainer, "train_step", taken_over)
    assert run_pretraining_job(job_id, api.settings, store=api.store, progress_interval_s=0.01) is None
    job = api.request("GET", f"/v1/pretraining/{job_id}", role="viewer").json()
    assert job["status"] == "running" and job["error"] is None
    assert api.request("GET", "/v1/policies/arm-7", role="viewer").status_code == 404


def test_a_pretraining_dataset_is_bounded_by_the_upload_limit_before_it_is_read(
    settings, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    """A few KiB of HDF5 declaring 7 MB of never-written frames, under a 1 MiB upload limit: refused
    from the declared shapes (the check used to read up to 16 MiB or 200x the file's size)."""
    import h5py

    from tests.test_service_support import make_api

    path = tmp_path / "fill.hdf5"
    with h5py.File(path, "w") as file:
        for index in range(6):
            demo = file.create_group(f"data/demo_{index}")
            demo.attrs["language_instruction"] = "push"
            demo.create_dataset("actions", shape=(50_000, 2), dtype="f4", chunks=(50_000, 2))
            demo.create_dataset("obs/state", shape=(50_000, 4), dtype="f4", chunks=(50_000, 4))
    assert path.stat().st_size < 64 << 10
    for api in make_api(settings.model_copy(update={"max_upload_bytes": 1 << 20})):
        response = _start(api, [path])
        assert response.status_code == 413, response.text
        assert response.json()["error"]["code"] == "too_large"
