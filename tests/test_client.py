"""The Python client against the real app (TestClient transport): every resource round-trips into the
client's dataclasses, errors carry the server's codes, and a stage taught through the client is waited
for, listed and acted on."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from clare.data.lerobot import write_lerobot
from clare_client import ClareClient, ClientError, StageFailedError
from clare_client.models import Policy, Stage
from tests.test_service_support import (
    STATE_SCHEMA,
    TINY,
    Api,
    api_fixture,  # noqa: F401  (fixture)
    episodes,
)
from tests.test_worker_support import QUICK
from worker.pipeline import run_stage_job

STATE = [0.1, -0.2, 0.3, 0.0]


def _client(api: Api, role: str = "admin") -> ClareClient:
    return ClareClient.from_httpx(api.client, api.keys[role])


def _policy(api: Api, name: str = "arm") -> Policy:
    return _client(api).create_policy(name, STATE_SCHEMA.to_dict(), preset="tiny", overrides=TINY)


def _dataset_dir(tmp_path: Path, task: str = "push the block") -> Path:
    return write_lerobot(episodes(STATE_SCHEMA, count=2, length=20, task=task), tmp_path / "lerobot")


def test_policies_keys_health_and_metrics(api: Api) -> None:
    admin = _client(api)
    assert admin.health() == {"status": "ok"}
    created = _policy(api)
    assert isinstance(created, Policy) and created.current_version == 0
    assert [p.name for p in admin.list_policies()] == ["arm"]
    assert admin.get_policy("arm").base_artifact == created.base_artifact
    assert admin.ready()["policies"] == 1
    assert "clare_" in admin.metrics()

    key = admin.create_key("robot", "arm-1")
    assert key.role == "robot" and key.key
    assert key.id in [k.id for k in admin.list_keys()]
    robot = ClareClient.from_httpx(api.client, key.key)
    assert robot.act("arm", STATE, "push").actions.shape == (16, STATE_SCHEMA.action_dim)
    assert admin.revoke_key(key.id).revoked_at is not None


def test_errors_carry_the_servers_code_and_status(api: Api) -> None:
    _policy(api)
    with pytest.raises(ClientError) as missing:
        _client(api, "viewer").get_policy("nope")
    assert (missing.value.status, missing.value.code) == (404, "unknown_policy")
    assert "nope" in missing.value.message
    with pytest.raises(ClientError) as taken:
        _policy(api)
    assert (taken.value.status, taken.value.code) == (409, "policy_exists")
    with pytest.raises(ClientError) as forbidden:
        _client(api, "robot").create_key("admin")
    assert forbidden.value.status == 403
    with pytest.raises(ClientError) as unauthenticated:
        ClareClient.from_httpx(api.client).list_policies()
    assert unauthenticated.value.status == 401
    with pytest.raises(ClientError) as bad:
        _client(api, "robot").act("arm", [0.1, 0.2], "push")
    assert (bad.value.status, bad.value.code) == (422, "bad_shape")
    with pytest.raises(ClientError) as no_file:
        _client(api, "operator").upload_dataset("arm", Path("/nonexistent/data"))
    assert no_file.value.code == "file_not_found" and no_file.value.status is None


def test_act_json_and_msgpack_give_the_same_chunk(api: Api) -> None:
    _policy(api)
    robot = _client(api, "robot")
    as_json = robot.act("arm", STATE, "push", seed=2, encoding="json")
    packed = robot.act("arm", np.asarray(STATE), "push", seed=2, encoding="msgpack")
    np.testing.assert_array_equal(as_json.actions, packed.actions)
    assert packed.actions.dtype == np.float32 and packed.model_version == 0
    assert packed.latency_ms >= packed.timing.total_ms > 0
    assert not np.array_equal(robot.act("arm", STATE, "push", seed=3).actions, packed.actions)
    with pytest.raises(ValueError, match="encoding"):
        robot.act("arm", STATE, "push", encoding="xml")  # type: ignore[arg-type]


def test_a_stage_taught_through_the_client(api: Api, tmp_path: Path) -> None:
    _policy(api)
    operator = _client(api, "operator")
    dataset = operator.upload_dataset("arm", _dataset_dir(tmp_path))  # a directory goes as .tar.gz
    assert dataset.format == "lerobot" and dataset.num_episodes == 2 and not dataset.duplicate
    assert [d.id for d in operator.list_datasets("arm")] == [dataset.id]
    assert operator.get_dataset("arm", dataset.id).sha256 == dataset.sha256

    stage = operator.create_stage("arm", dataset.id, QUICK)
    assert (stage.index, stage.status) == (1, "queued")
    with pytest.raises(TimeoutError, match="still queued"):
        operator.wait_for_stage("arm", 1, poll=0.05, timeout=0.2)

    seen: list[Stage] = []
    worker = threading.Thread(
        target=run_stage_job, args=(stage.id, api.settings), kwargs={"store": api.store}
    )
    worker.start()
    try:
        ready = operator.wait_for_stage("arm", 1, poll=0.1, timeout=120, on_progress=seen.append)
    finally:
        worker.join()
    assert ready.status == "ready" and ready.record is not None
    assert seen[-1].status == "ready" and all(isinstance(s, Stage) for s in seen)
    assert [s.index for s in operator.list_stages("arm")] == [1]
    adapters = operator.list_adapters("arm")
    assert adapters and {a.stage for a in adapters} == {1}
    discriminators = operator.list_discriminators("arm")
    assert {d.adapter_id for d in discriminators} <= {a.id for a in adapters}
    assert operator.list_evaluations("arm") == []
    assert operator.get_policy("arm").current_version == 1

    chunk = _client(api, "robot").act("arm", STATE, "push the block", version=1, seed=0)
    assert chunk.model_version == 1 and chunk.novelty is not None and chunk.routing

    with pytest.raises(ClientError) as finished:
        operator.cancel_stage("arm", 1)
    assert finished.value.code == "stage_finished"
    second = operator.create_stage("arm", dataset.id, QUICK)
    assert operator.cancel_stage("arm", second.index).status == "cancelled"
    with pytest.raises(StageFailedError) as cancelled:
        operator.wait_for_stage("arm", second.index, poll=0.05, timeout=5)
    assert cancelled.value.stage.status == "cancelled"


def test_evaluation_requests_are_checked_by_the_server(api: Api) -> None:
    _policy(api)
    with pytest.raises(ClientError) as nothing_learned:
        _client(api, "operator").create_evaluation("arm", rollouts=2)
    assert nothing_learned.value.status in (404, 422)


def test_act_chunks_serve_a_simulator_batch_one_request_per_row(api: Api) -> None:
    import torch

    from clare_client.sim import ActChunks

    _policy(api)
    batch = {
        "observation.state": torch.tensor([STATE, STATE, [0.0, 0.0, 0.0, 1.0]]),
        "task": ["push", "push", "push"],
    }
    with ActChunks(_client(api, "robot"), "arm", version=0, concurrency=2) as provider:
        first = provider(batch, [5, 5, 6])
        second = provider(batch, [7, 8, 9])
        again = provider(batch, [5, 5, 6])
    assert first.shape == (3, 16, STATE_SCHEMA.action_dim)
    np.testing.assert_array_equal(first[0], first[1])  # one seed, one observation: the same chunk
    assert not np.array_equal(first[:2], second[:2])  # other seeds, other chunks
    np.testing.assert_array_equal(first, again)  # the same seeds: the evaluation repeats exactly
    expected = _client(api, "robot").act("arm", STATE, "push", seed=5).actions
    np.testing.assert_array_equal(first[0], expected)
    assert provider.versions == {0} and len(provider.latencies_ms) == 9
    with pytest.raises(ValueError, match="concurrency"):
        ActChunks(_client(api), "arm", concurrency=0)


def test_act_chunks_split_the_simulators_state_over_a_policys_state_keys(api: Api) -> None:
    import torch

    from clare_client.sim import ActChunks

    env = "observation.environment_state"
    keys = [("observation.state", 4), (env, 35)]
    schema = {"state_dim": 39, "action_dim": 4, "cameras": {}, "state_keys": [list(k) for k in keys]}
    _client(api).create_policy("split", schema, preset="tiny", overrides=TINY)
    states = torch.linspace(-1, 1, 2 * 39).reshape(2, 39)
    batch = {"observation.state": states, "task": ["reach", "reach"]}
    robot = _client(api, "robot")
    with ActChunks(robot, "split", state_keys=keys) as provider:
        chunks = provider(batch, [3, 4])
    for row, seed in enumerate((3, 4)):
        state = states[row].numpy()
        expected = robot.act("split", state[:4], "reach", features={env: state[4:]}, seed=seed).actions
        np.testing.assert_array_equal(chunks[row], expected)
    with ActChunks(robot, "split") as unsplit, pytest.raises(ClientError) as refused:
        unsplit(batch, [3, 4])
    assert refused.value.code == "missing_feature" and "= 39 values" in str(refused.value)
    short = ActChunks(robot, "split", state_keys=[("observation.state", 4), (env, 30)])
    with short, pytest.raises(ValueError, match="= 34, the simulator gives 39"):
        short(batch, [3, 4])
    with pytest.raises(ValueError, match="must include 'observation.state'"):
        ActChunks(robot, "split", state_keys=[(env, 39)])
