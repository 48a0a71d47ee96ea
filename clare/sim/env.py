"""One Meta-World task as an environment with seeded resets and the observations of an ObsConfig."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clare.sim.tasks import GOAL_DIMS, MAX_EPISODE_STEPS, PROPRIO_DIM, ObsConfig, TaskSpec, get_task


@dataclass
class Observation:
    """One frame: what the policy sees (``state``, ``images``) and the full state the expert reads."""

    state: np.ndarray  # (S,) float32
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (H, W, 3) uint8
    full_state: np.ndarray | None = None  # (39,) float64, the privileged Meta-World observation


@dataclass
class Step:
    observation: Observation
    reward: float
    success: bool
    truncated: bool


class SimEnv:
    """A Meta-World v3 task whose initial configuration (object and goal positions) is fixed by a seed.

    The same seed always gives the same configuration, so evaluation seeds are reproducible and
    distinct from demonstration seeds. Episodes are truncated at ``max_steps`` (Meta-World's 500).
    """

    def __init__(
        self, task: TaskSpec | str, obs: ObsConfig | None = None, max_steps: int = MAX_EPISODE_STEPS
    ):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        self.task = task if isinstance(task, TaskSpec) else get_task(task)
        self.obs = obs or ObsConfig()
        if not 1 <= max_steps <= MAX_EPISODE_STEPS:
            raise ValueError(f"max_steps must be in [1, {MAX_EPISODE_STEPS}], got {max_steps}")
        self.max_steps = max_steps
        self._env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{self.task.env_name}-goal-observable"]()
        # Draw each reset's configuration from the env's own generator, which seed() resets.
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        self._renderer = None
        if self.obs.mode == "rgb":
            from clare.sim.render import CameraRenderer

            height, width = self.obs.image_size
            self._renderer = CameraRenderer(self._env.model, height, width)
        self._expert: Any = None
        self._last: np.ndarray | None = None
        self.steps = 0
        self.episode_return = 0.0  # Meta-World's dense reward summed: progress even without success

    def reset(self, seed: int) -> Observation:
        self._env.seed(int(seed))
        full, _ = self._env.reset()
        self.steps = 0
        self.episode_return = 0.0
        return self._observe(full)

    def step(self, action: np.ndarray, render: bool = True) -> Step:
        """One control step. ``render=False`` skips the cameras (the observation then has no images):
        a receding-horizon rollout only looks at the frame after its last executed action."""
        if self._last is None:
            raise RuntimeError("reset() the environment before stepping it")
        if self.steps >= self.max_steps:
            raise RuntimeError(f"the episode already ended after {self.max_steps} steps; reset() first")
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
        if action.shape != (4,):
            raise ValueError(f"a Meta-World action has 4 values (dx, dy, dz, grip), got shape {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError(f"action is not finite: {action}")
        full, reward, _, _, info = self._env.step(action)
        self.steps += 1
        self.episode_return += float(reward)
        observation = self._observe(full, render)
        return Step(observation, float(reward), bool(info["success"]), self.steps >= self.max_steps)

    def expert_action(self) -> np.ndarray:
        """The scripted expert's action for the current state, clipped to the action space."""
        if self._last is None:
            raise RuntimeError("reset() the environment before asking the expert")
        if self._expert is None:
            import metaworld.policies

            self._expert = getattr(metaworld.policies, self.task.expert_class_name)()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the experts warn that their gains exceed the action range
            action = self._expert.get_action(self._last)
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)

    def _observe(self, full: np.ndarray, render: bool = True) -> Observation:
        self._last = np.asarray(full, dtype=np.float64)
        if self._renderer is None:
            state = self._last.astype(np.float32)
            if self.obs.goal == "hidden":
                state[GOAL_DIMS] = 0.0
            return Observation(state, {}, self._last)
        images = (
            {cam: self._renderer.render(self._env.data, cam) for cam in self.obs.cameras} if render else {}
        )
        return Observation(self._last[:PROPRIO_DIM].astype(np.float32), images, self._last)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()
