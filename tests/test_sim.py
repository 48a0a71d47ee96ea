"""The Meta-World simulator: task registry, scripted demonstrations and batched rollouts."""

from __future__ import annotations

import importlib.util
import json
import warnings

import numpy as np
import pytest

from clare.sim.tasks import (
    CW10,
    PRETRAIN,
    SEQUENCES,
    TASKS,
    ObsConfig,
    feature_schema,
    get_sequence,
    get_task,
)
from tests.conftest import require

sim = pytest.mark.sim


def needs_simulator() -> None:
    require(importlib.util.find_spec("metaworld") is not None, "metaworld is not installed (the sim extra)")


class ExpertProvider:
    """Meta-World's scripted experts as a chunk provider: one action per chunk, from the full state."""

    def __init__(self, horizon: int = 1) -> None:
        import metaworld.policies

        self.horizon = horizon
        self.calls: list[int] = []
        self.experts = {
            t.instruction: getattr(metaworld.policies, t.expert_class_name)() for t in TASKS.values()
        }

    def __call__(self, batch: dict, seeds: list[int]) -> np.ndarray:
        state = batch["observation.state"].numpy()
        self.calls.append(len(state))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            actions = np.stack(
                [self.experts[task].get_action(s) for task, s in zip(batch["task"], state, strict=True)]
            )
        return np.repeat(actions[:, None, :], self.horizon, axis=1)


def test_registry_covers_all_tasks_with_distinct_instructions() -> None:
    assert len(TASKS) == 50
    instructions = [task.instruction for task in TASKS.values()]
    assert len(set(instructions)) == len(instructions)
    assert set(CW10) <= set(TASKS)
    assert len(CW10) == 10
    assert set(PRETRAIN) <= set(TASKS)
    assert not set(PRETRAIN) & set(CW10)
    assert [t.name for t in get_sequence("cw10")] == list(CW10)
    assert SEQUENCES["pretrain"] == PRETRAIN


def test_task_names_and_sequences_are_checked() -> None:
    assert get_task("hammer-v3") is get_task("hammer")
    assert get_task("peg-insert-side").expert_class_name == "SawyerPegInsertionSideV3Policy"
    with pytest.raises(ValueError, match="did you mean hammer"):
        get_task("hamer")
    assert [t.name for t in get_sequence("push, reach")] == ["push", "reach"]
    with pytest.raises(ValueError, match="twice"):
        get_sequence("push,push")
    with pytest.raises(ValueError, match="empty task sequence"):
        get_sequence(" , ")


def test_observation_schemas() -> None:
    state = feature_schema("state")
    assert (state.state_dim, state.action_dim, state.cameras) == (39, 4, {})
    rgb = ObsConfig("rgb", cameras=("corner3", "gripperPOV"), image_size=(32, 48)).schema
    assert rgb.state_dim == 4  # hand position and gripper only: no object state
    assert rgb.cameras == {"corner3": (32, 48), "gripperPOV": (32, 48)}
    with pytest.raises(ValueError, match="unknown camera"):
        ObsConfig("rgb", cameras=("nope",))
    with pytest.raises(ValueError, match="observation mode"):
        ObsConfig("depth")  # type: ignore[arg-type]


@sim
def test_state_demos_are_successful_and_match_schema() -> None:
    needs_simulator()
    from clare.sim.demos import demo_seed, generate_demos
    from clare.sim.env import SimEnv

    dataset = generate_demos("button-press-topdown", 2, "state", seed=3, label="executed", progress=False)
    dataset.validate()
    assert len(dataset.episodes) == 2
    assert dataset.schema == feature_schema("state")
    assert dataset.tasks == [get_task("button-press-topdown").instruction]
    env = SimEnv("button-press-topdown")
    try:
        for attempt, episode in enumerate(dataset.episodes):
            assert episode.state.shape == (episode.length, 39) and episode.state.dtype == np.float32
            assert episode.action.shape == (episode.length, 4) and episode.action.dtype == np.float32
            assert np.abs(episode.action).max() <= 1.0
            assert 5 < episode.length < 500
            # Replaying the executed actions from the episode's seed reproduces it and ends in success.
            first = env.reset(demo_seed(3, attempt))
            assert np.allclose(first.state, episode.state[0])
            successes = [env.step(action).success for action in episode.action]
            assert any(successes[-10:])
    finally:
        env.close()


@sim
def test_demos_drop_failures_and_say_so() -> None:
    needs_simulator()
    from clare.sim.demos import generate_demos

    with pytest.raises(ValueError, match="succeeded in only 0 of 2 attempts"):
        generate_demos("hammer", 1, "state", max_steps=10, max_attempts=2, progress=False)


@sim
def test_rgb_demos_have_images_and_proprioception_only() -> None:
    needs_simulator()
    from clare.sim.demos import generate_demos

    obs = ObsConfig("rgb", cameras=("corner3", "gripperPOV"), image_size=(32, 32))
    dataset = generate_demos("button-press-topdown", 1, obs, seed=1, progress=False)
    dataset.validate()
    (episode,) = dataset.episodes
    assert episode.state.shape == (episode.length, 4)
    for cam in ("corner3", "gripperPOV"):
        frames = episode.images[cam]
        assert frames.shape == (episode.length, 32, 32, 3) and frames.dtype == np.uint8
        assert frames.std() > 5  # a rendered scene, not a blank buffer
    assert np.abs(np.diff(episode.images["corner3"].astype(np.int16), axis=0)).sum() > 0  # the arm moves


@sim
def test_expert_rollouts_succeed_and_are_deterministic() -> None:
    needs_simulator()
    from clare.sim.rollout import evaluate, evaluation_seeds

    provider = ExpertProvider()
    first = evaluate(provider, "button-press-topdown", n_rollouts=3, progress=False)
    assert first.success_rate == 1.0
    assert [e.seed for e in first.episodes] == evaluation_seeds("button-press-topdown", 3)
    assert all(e.success and e.steps < 500 for e in first.episodes)
    assert max(provider.calls) == 3  # one provider call serves every running rollout
    again = evaluate(ExpertProvider(), "button-press-topdown", n_rollouts=3, progress=False)
    assert again.to_dict() == first.to_dict()
    json.dumps(first.to_dict())


def test_evaluation_seeds_are_fixed_per_task_and_apart_from_demo_seeds() -> None:
    from clare.sim.demos import demo_seed
    from clare.sim.rollout import evaluation_seeds

    assert evaluation_seeds("push", 5) == evaluation_seeds("push", 5)
    assert not set(evaluation_seeds("push", 5)) & set(evaluation_seeds("push-back", 5))
    assert min(evaluation_seeds("push", 5)) > demo_seed(999, 99_999)


@sim
def test_receding_horizon_executes_n_action_steps_per_chunk() -> None:
    needs_simulator()
    from clare.sim.rollout import evaluate

    calls = []

    def still(batch: dict, seeds: list[int]) -> np.ndarray:
        calls.append(len(batch["task"]))
        return np.zeros((len(batch["task"]), 16, 4), dtype=np.float32)

    result = evaluate(still, "reach", n_rollouts=2, n_action_steps=8, max_steps=40, progress=False)
    assert result.success_rate == 0.0
    assert [e.steps for e in result.episodes] == [40, 40]
    assert calls == [2] * 5  # 40 steps / 8 per chunk


@sim
def test_more_rollouts_than_environments_all_run_when_a_whole_round_ends_together() -> None:
    needs_simulator()
    from clare.sim.rollout import Evaluator

    def still(batch: dict, seeds: list[int]) -> np.ndarray:
        return np.zeros((len(batch["task"]), 16, 4), dtype=np.float32)

    # 5 rollouts on 2 environments: every round's rollouts hit max_steps together, leaving none running
    with Evaluator("state", max_envs=2, max_steps=16) as evaluator:
        result = evaluator.evaluate(still, ["reach"], n_rollouts=5, progress=False)["reach"]
    assert len(result.episodes) == 5
    assert [e.steps for e in result.episodes] == [16] * 5


@sim
def test_bad_chunks_get_clear_errors() -> None:
    needs_simulator()
    from clare.sim.rollout import evaluate

    with pytest.raises(ValueError, match=r"shape \(batch=1, horizon, 4\)"):
        evaluate(lambda b, s: np.zeros((1, 8, 3)), "reach", seeds=[1], max_steps=10, progress=False)
    with pytest.raises(ValueError, match="NaN"):
        evaluate(lambda b, s: np.full((1, 8, 4), np.nan), "reach", seeds=[1], max_steps=10, progress=False)


@sim
def test_worker_processes_match_in_process_results() -> None:
    needs_simulator()
    from clare.sim.rollout import Evaluator

    tasks = ["button-press-topdown", "reach"]
    with Evaluator("state", workers=1) as local:
        expected = local.evaluate(ExpertProvider(), tasks, n_rollouts=2, progress=False)
    with Evaluator("state", workers=2) as pool:
        got = pool.evaluate(ExpertProvider(), tasks, n_rollouts=2, progress=False)
        reused = pool.evaluate(ExpertProvider(), tasks, n_rollouts=2, progress=False)
    assert {k: v.to_dict() for k, v in got.items()} == {k: v.to_dict() for k, v in expected.items()}
    assert {k: v.to_dict() for k, v in reused.items()} == {k: v.to_dict() for k, v in expected.items()}
    assert all(result.success_rate == 1.0 for result in expected.values())


class NoisyPolicy:
    """A stand-in policy whose chunks depend on the seeds it is given, as a flow-matching policy's do."""

    def predict_action_chunk(self, batch: dict, *, seeds: list[int]) -> np.ndarray:
        return np.stack([np.random.default_rng(seed).uniform(-1, 1, size=(16, 4)) for seed in seeds])


@sim
def test_seeded_policy_rollouts_are_reproducible() -> None:
    needs_simulator()
    from clare.sim.rollout import Evaluator, PolicyChunks

    with Evaluator("state", max_steps=40) as evaluator:
        provider = PolicyChunks(NoisyPolicy())
        first = evaluator.evaluate(provider, ["reach", "push"], n_rollouts=2, progress=False, seed=7)
        again = evaluator.evaluate(provider, ["reach", "push"], n_rollouts=2, progress=False, seed=7)
        other = evaluator.evaluate(provider, ["reach", "push"], n_rollouts=2, progress=False, seed=8)
    assert {k: v.to_dict() for k, v in again.items()} == {k: v.to_dict() for k, v in first.items()}
    returns = [e.episode_return for result in first.values() for e in result.episodes]
    assert len(set(returns)) == len(returns)  # every seed is a different configuration
    assert returns != [e.episode_return for result in other.values() for e in result.episodes]


@sim
@pytest.mark.slow
def test_flow_matching_policy_runs_in_closed_loop() -> None:
    needs_simulator()
    from clare.policy.configuration import PolicyConfig
    from clare.policy.modeling import FlowMatchingPolicy
    from clare.sim.rollout import PolicyChunks, evaluate

    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    policy = FlowMatchingPolicy(PolicyConfig.preset("tiny", feature_schema("state"))).eval()
    results = [
        evaluate(PolicyChunks(policy), "reach", n_rollouts=2, max_steps=24, progress=False, seed=1).to_dict()
        for _ in range(2)
    ]
    assert results[0] == results[1]
    assert [e["steps"] for e in results[0]["episodes"]] == [24, 24]


@sim
def test_rgb_rollouts_give_the_policy_fresh_frames_and_no_object_state() -> None:
    needs_simulator()
    from clare.sim.rollout import evaluate

    obs = ObsConfig("rgb", cameras=("corner3",), image_size=(32, 32))
    frames: list[np.ndarray] = []

    def provider(batch: dict, seeds: list[int]) -> np.ndarray:
        assert batch["observation.state"].shape == (2, 4)
        images = batch["observation.images.corner3"].numpy()
        assert images.shape == (2, 32, 32, 3) and images.dtype == np.uint8
        frames.append(images)
        return np.tile(np.array([0.0, 0.0, 1.0, 0.0]), (2, 16, 1))  # lift the hand: the view changes

    result = evaluate(
        provider, "reach", n_rollouts=2, obs_mode=obs, n_action_steps=8, max_steps=24, progress=False
    )
    assert [e.steps for e in result.episodes] == [24, 24]
    assert len(frames) == 3
    assert all(f.std() > 5 for f in frames)
    assert not np.array_equal(frames[0], frames[1])
