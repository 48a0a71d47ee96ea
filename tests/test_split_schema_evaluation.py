"""A policy whose state is split over LeRobot's keys (observation.state 4 + observation.environment_state
35 = Meta-World's 39) is evaluated in the simulator, the simulator's state read by the keys in order;
and messages about schemas that do not fit say how the keys add up."""

from __future__ import annotations

import tarfile
from pathlib import Path

import numpy as np
import pytest

from clare.data import FeatureSchema
from clare.data.errors import DatasetError
from clare.data.lerobot import write_lerobot
from clare.data.loading import check_schema
from clare.sim.tasks import ObsConfig
from service.jobs.evaluations import not_simulatable, sim_observation
from tests.test_data_video import add_state_key
from tests.test_service_support import Api, api_fixture, episodes  # noqa: F401  (fixture)
from tests.test_worker_support import submit_stage
from worker.pipeline import run_stage_job

ENV = "observation.environment_state"
SPLIT = FeatureSchema(39, 4, state_keys=(("observation.state", 4), (ENV, 35)))
SHORT = FeatureSchema(34, 4, state_keys=(("observation.state", 4), (ENV, 30)))


def test_split_keys_that_add_up_to_the_simulators_state_are_simulatable() -> None:
    assert sim_observation(SPLIT) == ObsConfig("state")
    assert SPLIT.joined == ObsConfig("state").schema == FeatureSchema(39, 4)
    assert sim_observation(SHORT) is None
    assert sim_observation(FeatureSchema(39, 4, state_keys=((ENV, 35), ("observation.state", 4)))) == (
        ObsConfig("state")
    )  # any order adds up: the keys are read in the policy's own order
    rgb = ObsConfig("rgb").schema
    split_rgb = FeatureSchema(4, 4, dict(rgb.cameras), state_keys=(("observation.state", 3), (ENV, 1)))
    assert sim_observation(split_rgb) == ObsConfig("rgb")


def test_a_schema_that_does_not_fit_says_how_its_keys_add_up() -> None:
    assert SPLIT.describe_state() == f"observation.state (4) + {ENV} (35) = 39"
    assert FeatureSchema(39, 4).describe_state() == "observation.state (39)"
    message = not_simulatable("arm", SHORT)
    assert f"observation.state (4) + {ENV} (30) = 34" in message
    assert "a state of 39 values" in message and "takes 4 action values" in message
    with pytest.raises(DatasetError) as missing:
        check_schema(FeatureSchema(39, 4), SPLIT)
    assert missing.value.code == "schema_mismatch"
    assert f"the policy's state is observation.state (4) + {ENV} (35) = 39" in missing.value.message
    assert "the dataset's observation.state (39)" in missing.value.message
    with pytest.raises(DatasetError) as size:
        check_schema(SHORT, SPLIT)
    assert f"{ENV} (30) = 34" in size.value.message and f"{ENV} (35) = 39" in size.value.message


def _split_archive(tmp_path: Path, task: str) -> Path:
    """A LeRobot dataset of ``task`` whose 39 state values are split into 4 + 35, as .tar.gz."""
    full = episodes(FeatureSchema(39, 4), count=2, length=20, task=task, seed=0)
    hand = episodes(FeatureSchema(4, 4), count=2, length=20, task=task, seed=0)
    for whole, part in zip(full.episodes, hand.episodes, strict=True):
        part.state[:] = whole.state[:, :4]
        part.action[:] = whole.action
    root = write_lerobot(hand, tmp_path / "split")
    add_state_key(root, ENV, np.concatenate([e.state[:, 4:] for e in full.episodes]))
    archive = tmp_path / "split.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(root, arcname="split")
    return archive


def test_a_split_schema_policy_evaluates_in_simulation_with_its_keys_in_order(
    api: Api, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from clare.sim import rollout
    from service.registry.models import Policy
    from service.registry.session import session_factory, session_scope
    from service.registry.versions import VersionLoader
    from worker.evaluation import run_evaluation_job

    api.create_policy("split", SPLIT)
    uploaded = api.upload("split", _split_archive(tmp_path, "reach-v3"))
    assert uploaded.status_code == 201, uploaded.text
    stage = submit_stage(api, "split", uploaded.json()["id"])
    assert run_stage_job(stage["id"], api.settings, store=api.store).finished == {stage["id"]: "ready"}

    played: list[dict] = []
    evaluate = rollout.Evaluator.evaluate

    def recording(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        played.append(evaluate(self, *args, **kwargs))
        return played[-1]

    monkeypatch.setattr(rollout.Evaluator, "evaluate", recording)
    body = {"rollouts": 3, "max_steps": 12, "seed": 5}
    response = api.request("POST", "/v1/policies/split/evaluations", role="operator", json=body)
    assert response.status_code == 202, response.text  # was 422 not_simulatable
    rates = run_evaluation_job(response.json()["job_id"], api.settings, store=api.store)
    assert rates is not None and set(rates) == {1}
    listed = api.request("GET", "/v1/policies/split/evaluations", role="viewer").json()
    assert [(e["task"], e["rollouts"]) for e in listed] == [("reach", 3)]

    # The model read the simulator's 39 values as observation.state (4) then the environment (35):
    # the same rollouts as the model fed the full state in process.
    with session_scope(api.settings.database_url) as session:
        policy_id = session.query(Policy.id).filter_by(name="split").scalar()
    model = VersionLoader(session_factory(api.settings.database_url), api.store, tmp_path / "cache").load(
        policy_id, 1
    )
    with rollout.Evaluator("state", max_envs=16, max_steps=12) as bench:
        direct = evaluate(bench, rollout.PolicyChunks(model), ["reach"], 3, progress=False, seed=5)
    service = [(e.seed, e.success, e.steps, e.episode_return) for e in played[0]["reach"].episodes]
    assert service == [(e.seed, e.success, e.steps, e.episode_return) for e in direct["reach"].episodes]
    assert rates[1] == pytest.approx(direct["reach"].success_rate)


def test_an_act_body_that_does_not_fit_the_split_state_says_how_the_keys_add_up() -> None:
    import json

    from service.core.errors import ApiError
    from service.serving.observations import JSON, decode

    def refusal(observation: dict) -> ApiError:
        body = json.dumps({"observation": observation, "task": "reach"}).encode()
        with pytest.raises(ApiError) as caught:
            decode(body, JSON, SPLIT)
        return caught.value

    sums = f"the policy's state is observation.state (4) + {ENV} (35) = 39 values"
    missing = refusal({"observation.state": [0.0] * 39})  # the simulator's state, unsplit
    assert missing.code == "missing_feature" and missing.message == (
        f"observation is missing {ENV!r}: {sums}"
    )
    short = refusal({"observation.state": [0.0] * 4, ENV: [0.0] * 30})
    assert short.code == "bad_shape"
    assert short.message == f"{ENV} has shape (30,), expected (35,): {sums}"
    assert (
        decode(
            json.dumps(
                {"observation": {"observation.state": [0.0] * 4, ENV: [1.0] * 35}, "task": "t"}
            ).encode(),
            JSON,
            SPLIT,
        ).state.tolist()
        == [0.0] * 4 + [1.0] * 35
    )
