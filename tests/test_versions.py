"""The one policy-version loader: what serving, the stage pipeline and evaluations get for a version
that is ready, missing or broken, and that the API and the worker report the same problem alike."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from sqlalchemy import update

from clare.continual import ClareConfig
from service.registry import stages
from service.registry.models import Policy, Stage
from service.registry.session import session_factory, session_scope
from service.registry.versions import IncompleteVersion, VersionLoader, VersionNotFound
from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
    episodes,
    hdf5_file,
)
from worker.pipeline import run_stage_job


def _loader(api: Api, tmp_path: Path) -> VersionLoader:
    return VersionLoader(session_factory(api.settings.database_url), api.store, tmp_path / "cache")


def _ready_stage_without_artifacts(api: Api, policy_id: int, tmp_path: Path) -> int:
    """A registry that claims stage 1 is ready and the policy at version 1, with no stage artifacts;
    stage 2 queued on top. Its id."""
    assert api.upload("arm", hdf5_file(episodes(STATE_SCHEMA), tmp_path)).status_code == 201
    dataset = api.request("GET", "/v1/policies/arm/datasets").json()[0]
    with session_scope(api.settings.database_url) as session:
        stage = stages.create(
            session,
            policy_id=policy_id,
            index=1,
            dataset_id=dataset["id"],
            hyperparameters={},
            config=ClareConfig(),
        )
        session.flush()
        session.execute(update(Stage).where(Stage.id == stage.id).values(status="ready"))
        session.execute(update(Policy).where(Policy.id == policy_id).values(current_version=1))
        queued = stages.create(
            session,
            policy_id=policy_id,
            index=2,
            dataset_id=dataset["id"],
            hyperparameters={},
            config=ClareConfig(),
        )
        session.flush()
        return queued.id


def test_version_0_is_the_base_checkpoint_in_eval_mode(api: Api, tmp_path: Path) -> None:
    policy = api.create_policy("arm")
    loader = _loader(api, tmp_path)
    artifacts = loader.artifacts(policy["id"], 0)
    assert (artifacts.base, artifacts.stages) == (policy["base_artifact"], ())
    model = loader.load(policy["id"], 0)
    assert model.num_stages == 0 and not model.training
    served = api.app.state.services.pool.versions.load(policy["id"], 0)
    for (name, ours), (_, theirs) in zip(
        model.state_dict().items(), served.state_dict().items(), strict=True
    ):
        assert torch.equal(ours, theirs), name


def test_a_version_the_registry_does_not_have_ready_is_not_found(api: Api, tmp_path: Path) -> None:
    policy = api.create_policy("arm")
    loader = _loader(api, tmp_path)
    with pytest.raises(VersionNotFound) as missing:
        loader.load(policy["id"], 1)
    assert missing.value.code == "unknown_version"
    assert missing.value.message == "policy 'arm' has no ready version 1 (newest: 0)"
    with pytest.raises(VersionNotFound) as gone:
        loader.load(policy["id"] + 1, 0)
    assert gone.value.code == "unknown_policy"


def test_ready_stages_without_artifacts_are_one_error_for_serving_and_the_worker(
    api: Api, tmp_path: Path
) -> None:
    policy = api.create_policy("arm")
    queued = _ready_stage_without_artifacts(api, policy["id"], tmp_path)
    problem = "policy 'arm': stages [1] are ready but have no artifacts"
    with pytest.raises(IncompleteVersion) as broken:
        _loader(api, tmp_path).load(policy["id"], 1)
    assert str(broken.value) == problem
    assert run_stage_job(queued, api.settings, store=api.store).finished == {queued: "failed"}
    stage = api.request("GET", "/v1/policies/arm/stages/2").json()
    assert stage["error"] == f"IncompleteVersion: {problem}"
    # pinned to version 1, which cannot be loaded (unpinned, version 0 may answer: the refresher
    # loaded it before stage 1 was marked ready, and a broken version never replaces a loaded one)
    response = api.request(
        "POST",
        "/v1/policies/arm/act",
        role="robot",
        json={"observation": {"observation.state": [0.0] * 4}, "task": "t", "version": 1},
    )
    assert response.status_code == 503 and response.json()["error"]["code"] == "model_unavailable"
    assert problem in response.json()["error"]["message"]
