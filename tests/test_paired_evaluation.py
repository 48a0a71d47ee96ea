"""Paired evaluation: an episode's environment and flow noise are fixed by (run seed, task, episode,
chunk), and every row of a provider's batch is computed as if it were alone, so a frozen model gives
the same episodes of a task whatever else is evaluated beside it."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch

from clare.continual import ClareConfig, ClarePolicy
from clare.continual.expansion import LayerDecisionPlan
from clare.policy import FlowMatchingPolicy, PolicyConfig
from clare.sim.rollout import Evaluator, PolicyChunks, evaluation_seeds, noise_seed, padded
from clare.sim.tasks import feature_schema
from tests.conftest import require

sim = pytest.mark.sim
STEPS = 48  # six chunks of eight actions


def needs_simulator() -> None:
    require(importlib.util.find_spec("metaworld") is not None, "metaworld is not installed (the sim extra)")


def frozen_base() -> FlowMatchingPolicy:
    torch.manual_seed(0)
    config = PolicyConfig.preset("tiny", feature_schema("state"), text_encoder="hashed")
    return FlowMatchingPolicy(config).eval()


def grown_clare(stages: int = 3) -> ClarePolicy:
    """A CLARE model whose layers hold several adapters with random weights, so that observations of
    different tasks route to different adapters within one batch."""
    model = ClarePolicy(frozen_base(), ClareConfig.preset("small")).eval()
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for stage in range(1, stages + 1):
            model.grow(
                stage, {name: LayerDecisionPlan(True, stage - 1, "test") for name in model.layer_names}
            )
            for layer in model.expandable():
                for k in layer.adapters_of_stage(stage):
                    for p in layer.adapters[k].parameters():
                        p.copy_(torch.randn(p.shape, generator=generator) * 0.3)
                for p in layer.discriminator_of(stage).parameters():
                    p.copy_(torch.randn(p.shape, generator=generator) * 0.3)
    return model


def episodes(results: dict, task: str) -> list[tuple]:
    return [(e.seed, e.success, e.steps, e.episode_return) for e in results[task].episodes]


def test_evaluation_seeds_depend_on_the_run_seed_and_stay_32_bit() -> None:
    first, other = evaluation_seeds("push", 50, seed=0), evaluation_seeds("push", 50, seed=1)
    assert len(set(first)) == 50 and not set(first) & set(other)
    assert all(1_000_000_000 <= s < 2**32 for s in first + other)
    assert noise_seed(0, "push", first[0], 0) != noise_seed(0, "push", first[0], 1)
    assert noise_seed(0, "push", first[0], 0) != noise_seed(1, "push", first[0], 0)
    assert 0 <= noise_seed(3, "push", first[0], 7) < 2**63


@pytest.mark.parametrize("rows", [1, 3, 7, 8, 20])
def test_a_padded_row_is_computed_as_if_it_were_alone(rows: int) -> None:
    model = grown_clare()
    generator = torch.Generator().manual_seed(2)
    batch = {
        "observation.state": torch.randn(rows + 5, 39, generator=generator),
        "task": [f"instruction {i % 3}" + " now" * (i % 2) for i in range(rows + 5)],
    }
    seeds = list(range(100, 105 + rows))

    def predict(part: dict, noise: list[int]) -> torch.Tensor:
        return model.predict_action_chunk(part, seeds=noise)

    together = padded(predict, batch, seeds)
    alone = torch.cat(
        [
            padded(predict, {k: v[i : i + 1] for k, v in batch.items()}, seeds[i : i + 1])[:1]
            for i in range(rows + 5)
        ]
    )
    assert torch.equal(together[: rows + 5], alone)


@sim
@pytest.mark.parametrize("kind", ["base", "clare"])
def test_a_frozen_policy_replays_a_task_alone_or_after_another_task(kind: str) -> None:
    """The episodes of drawer-close do not change when reach and push are evaluated before it, nor
    with fewer simulators stepped at once: neither the noise nor the numerics depend on the batch."""
    needs_simulator()
    model = frozen_base() if kind == "base" else grown_clare()
    provider = PolicyChunks(model)
    with Evaluator("state", max_steps=STEPS) as evaluator:
        alone = evaluator.evaluate(provider, ["drawer-close"], n_rollouts=3, progress=False, seed=4)
        after = evaluator.evaluate(
            provider, ["reach", "push", "drawer-close"], n_rollouts=3, progress=False, seed=4
        )
    with Evaluator("state", max_steps=STEPS, max_envs=2) as narrow:
        few = narrow.evaluate(provider, ["push", "drawer-close"], n_rollouts=3, progress=False, seed=4)
    assert episodes(after, "drawer-close") == episodes(alone, "drawer-close")
    assert episodes(few, "drawer-close") == episodes(alone, "drawer-close")
    assert episodes(few, "push") == episodes(after, "push")
    returns = [r for *_, r in episodes(alone, "drawer-close")]
    assert len(set(returns)) == len(returns)  # three different episodes, not one repeated


@sim
def test_without_padding_a_task_s_episodes_depend_on_its_neighbours(monkeypatch) -> None:
    """The guard above is needed: computed on the batch as it comes, a row's answer changes in its last
    bits with the batch size, and the closed loop turns that into other episodes."""
    needs_simulator()
    import clare.continual.layer as layer
    import clare.sim.rollout as rollout

    monkeypatch.setattr(rollout, "MIN_ROWS", 1)
    monkeypatch.setattr(layer, "MIN_GROUP_ROWS", 1)
    provider = PolicyChunks(grown_clare())
    with Evaluator("state", max_steps=STEPS) as evaluator:
        alone = evaluator.evaluate(provider, ["drawer-close"], n_rollouts=3, progress=False, seed=4)
        after = evaluator.evaluate(
            provider, ["reach", "push", "drawer-close"], n_rollouts=3, progress=False, seed=4
        )
    assert episodes(after, "drawer-close") != episodes(alone, "drawer-close")


@sim
def test_another_run_seed_gives_other_episodes() -> None:
    needs_simulator()
    provider = PolicyChunks(frozen_base())
    with Evaluator("state", max_steps=STEPS) as evaluator:
        first = evaluator.evaluate(provider, ["reach"], n_rollouts=3, progress=False, seed=0)
        other = evaluator.evaluate(provider, ["reach"], n_rollouts=3, progress=False, seed=1)
    assert [e.seed for e in first["reach"].episodes] == evaluation_seeds("reach", 3, seed=0)
    assert not np.isin(
        [e.seed for e in other["reach"].episodes], [e.seed for e in first["reach"].episodes]
    ).any()
