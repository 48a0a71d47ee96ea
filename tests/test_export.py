"""Export any version as one archive; it loads back bit-identically and imports into another service,
which then serves identical chunks, shows the same stages and can keep learning."""

from __future__ import annotations

import io
import tarfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from clare.continual.checkpoint import read_export
from service.core.config import Settings
from service.registry.models import Policy
from service.registry.session import session_scope
from service.registry.versions import VersionLoader
from tests.test_service_support import Api, api_fixture, make_api  # noqa: F401  (fixture)
from tests.test_worker_support import (
    act,
    check_registry_matches_checkpoints,
    submit_stage,
    upload_task,
)
from worker.pipeline import run_stage_job


@pytest.fixture
def taught(api: Api, tmp_path: Path) -> Api:
    """Policy 'arm' at version 2, learned by the worker pipeline."""
    api.create_policy("arm", description="two tasks")
    ids = [
        submit_stage(api, "arm", upload_task(api, "arm", f"task {i}", i, tmp_path / f"d{i}"))["id"]
        for i in range(2)
    ]
    assert run_stage_job(ids[0], api.settings, store=api.store).finished == {ids[0]: "ready", ids[1]: "ready"}
    return api


@pytest.fixture
def other(tmp_path: Path) -> Iterator[Api]:
    settings = Settings(data_dir=tmp_path / "other-service")
    settings.ensure_dirs()
    yield from make_api(settings)


def _export(api: Api, version: int, path: Path) -> Path:
    response = api.request("GET", f"/v1/policies/arm/versions/{version}/export", role="operator")
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/gzip"
    assert f"arm-v{version}.clare.tar.gz" in response.headers["content-disposition"]
    path.write_bytes(response.content)
    return path


def _import(api: Api, archive: Path, name: str) -> object:
    with archive.open("rb") as handle:
        return api.request(
            "POST", "/v1/policies/import", data={"name": name}, files={"file": (archive.name, handle)}
        )


def test_an_export_loads_back_bit_identically(taught: Api, tmp_path: Path) -> None:
    archive = _export(taught, 2, tmp_path / "arm.tar.gz")
    model, manifest = read_export(archive)  # the archive as downloaded
    assert manifest["version"] == 2 and len(manifest["metadata"]["stages"]) == 2
    with tarfile.open(archive) as tar:
        tar.extractall(tmp_path / "x", filter="data")
    unpacked, _ = read_export(tmp_path / "x" / "export")  # or unpacked
    again = unpacked.state_dict()
    assert all(torch.equal(tensor, again[key]) for key, tensor in model.state_dict().items())
    with session_scope(taught.settings.database_url) as session:
        policy_id = session.query(Policy).filter_by(name="arm").one().id
    served = VersionLoader(taught.app.state.services.session_factory, taught.store, tmp_path / "cache").load(
        policy_id, 2
    )
    ours, theirs = model.state_dict(), served.state_dict()
    assert ours.keys() == theirs.keys()
    assert all(torch.equal(ours[key], theirs[key]) for key in ours)
    batch = {"observation.state": torch.tensor([[0.1, -0.2, 0.3, 0.0]]), "task": ["task 0"]}
    with torch.no_grad():
        assert torch.equal(
            model.predict_action_chunk(batch, seed=3), served.predict_action_chunk(batch, seed=3)
        )


def test_export_import_round_trip_gives_identical_chunks_and_history(
    taught: Api, other: Api, tmp_path: Path
) -> None:
    archive = _export(taught, 2, tmp_path / "arm.tar.gz")
    response = _import(other, archive, "arm")
    assert response.status_code == 201, response.text
    imported = response.json()
    assert imported["current_version"] == 2 and imported["description"] == "two tasks"
    taught.wait_served("arm", 2)
    other.wait_served("arm", 2)
    for seed in (0, 3):
        assert act(other, "arm", seed=seed)["actions"] == act(taught, "arm", seed=seed)["actions"]
    for path in ("stages", "adapters", "discriminators"):
        theirs = taught.request("GET", f"/v1/policies/arm/{path}", role="viewer").json()
        ours = other.request("GET", f"/v1/policies/arm/{path}", role="viewer").json()
        assert len(ours) == len(theirs) > 0, path
    stages = other.request("GET", "/v1/policies/arm/stages?include=record", role="viewer").json()
    assert [s["status"] for s in stages] == ["ready", "ready"]
    theirs = taught.request("GET", "/v1/policies/arm/stages?include=record", role="viewer").json()
    assert [(s["record"], s["summary"]) for s in stages] == [(s["record"], s["summary"]) for s in theirs]
    assert all(s["record"] and s["summary"] for s in stages)
    assert check_registry_matches_checkpoints(other.settings, other.store, "arm") == 2

    # The imported policy keeps learning: stage 3 on the other service.
    stage = submit_stage(other, "arm", upload_task(other, "arm", "task 2", 2, tmp_path / "d2"))
    assert run_stage_job(stage["id"], other.settings, store=other.store).finished == {stage["id"]: "ready"}

    # An earlier version exports too, and imports under another name.
    response = _import(other, _export(taught, 1, tmp_path / "v1.tar.gz"), "arm-v1")
    assert response.status_code == 201 and response.json()["current_version"] == 1
    body = {"observation": {"observation.state": [0.1, -0.2, 0.3, 0.0]}, "task": "task 1", "seed": 3}
    pinned = taught.request("POST", "/v1/policies/arm/act", role="robot", json={**body, "version": 1}).json()
    imported_v1 = other.request("POST", "/v1/policies/arm-v1/act", role="robot", json=body).json()
    assert imported_v1["model_version"] == 1 and imported_v1["actions"] == pinned["actions"]


def test_a_damaged_export_is_refused_and_records_nothing(taught: Api, other: Api, tmp_path: Path) -> None:
    archive = _export(taught, 2, tmp_path / "arm.tar.gz")
    damaged = tmp_path / "damaged.tar.gz"
    with tarfile.open(archive) as source, tarfile.open(damaged, "w:gz") as target:
        for member in source.getmembers():
            data = source.extractfile(member).read() if member.isfile() else None
            if member.name.endswith("stages/2/stage.safetensors"):
                data = data[:-1] + bytes([data[-1] ^ 1])
            target.addfile(member, io.BytesIO(data) if data is not None else None)
    response = _import(other, damaged, "arm")
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["code"] == "invalid_checkpoint" and "stages/2/stage.safetensors" in error["message"]
    assert "/tmp" not in error["message"] and str(other.settings.data_dir) not in error["message"]
    assert other.request("GET", "/v1/policies", role="viewer").json() == []


def test_exporting_a_version_that_is_not_there(taught: Api) -> None:
    for version in (3, -1):
        response = taught.request("GET", f"/v1/policies/arm/versions/{version}/export", role="operator")
        assert response.status_code == 404 and response.json()["error"]["code"] == "unknown_version"
    response = taught.request("GET", "/v1/policies/arm/versions/1/export", role="robot")
    assert response.status_code == 403
