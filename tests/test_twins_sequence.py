"""The twins sequence is what issue 24 needs it to be: same-scene pairs side by side, unknown to the
twins base, and solvable with the goal hidden because no expert of it reads the goal."""

from __future__ import annotations

import numpy as np
import pytest

from clare.sim.env import SimEnv
from clare.sim.tasks import GOAL_DIMS, PRETRAIN_TWINS, SEQUENCES, TWIN_PAIRS, TWINS, ObsConfig


def test_each_pair_sits_side_by_side_and_the_base_knows_none_of_them() -> None:
    assert SEQUENCES["twins"] == TWINS
    pairs = [TWINS[i : i + 2] for i in range(0, len(TWINS), 2)]
    assert all(pair in TWIN_PAIRS for pair in pairs), pairs
    assert not set(TWINS) & set(PRETRAIN_TWINS)


@pytest.mark.parametrize("task", TWINS)
def test_the_expert_acts_the_same_whatever_the_goal_says(task: str) -> None:
    """With the goal hidden, only the instruction tells twins apart; the demonstrations must not
    depend on the hidden goal either, or the task would not be learnable from what the policy sees."""
    env = SimEnv(task, ObsConfig(goal="hidden"), max_steps=60)
    rng = np.random.default_rng(0)
    try:
        env.reset(seed=3)
        for _ in range(60):
            action = env.expert_action()
            full = env._last.copy()
            env._last[GOAL_DIMS] = rng.uniform(-1.0, 1.0, size=3)
            moved_goal = env.expert_action()
            env._last = full
            np.testing.assert_array_equal(action, moved_goal)
            if env.step(action, render=False).truncated:
                break
    finally:
        env.close()
