"""Scripted demonstrations: Meta-World's expert policies, perturbed by action noise, successes only."""

from __future__ import annotations

from typing import Literal

import numpy as np

from clare.data import Episode, EpisodeDataset
from clare.progress import progress_bar
from clare.sim.env import SimEnv
from clare.sim.tasks import MAX_EPISODE_STEPS, ObsConfig, TaskSpec, get_task

DEMO_FPS = 20  # the paper's control rate in simulation
DEMO_SEED_STRIDE = 100_000  # demo seeds of run ``seed`` are seed * stride + attempt; eval seeds lie far above

ActionLabel = Literal["expert", "executed"]


def demo_seed(seed: int, attempt: int) -> int:
    """The environment seed of a demonstration attempt; below ``clare.sim.rollout.EVAL_SEED_BASE``."""
    if not 0 <= seed < 1000:
        raise ValueError(f"demonstration seed must be in [0, 1000), got {seed}")
    return seed * DEMO_SEED_STRIDE + attempt


def generate_demos(
    task: TaskSpec | str,
    n_episodes: int,
    obs_mode: ObsConfig | str = "state",
    seed: int = 0,
    action_noise: float = 0.1,
    steps_after_success: int = 5,
    max_steps: int = MAX_EPISODE_STEPS,
    label: ActionLabel = "expert",
    max_attempts: int | None = None,
    progress: bool = True,
) -> EpisodeDataset:
    """``n_episodes`` successful expert episodes of one task, as an EpisodeDataset.

    Each step executes the expert's action plus Gaussian noise (std ``action_noise``), so the
    demonstrations cover states slightly off the expert's path. With ``label="expert"`` the recorded
    action is the expert's clean action in that state (DART-style), which teaches a policy to steer
    back; ``"executed"`` records the noisy action actually taken. An episode ends
    ``steps_after_success`` steps after the task first succeeds; episodes that never succeed are dropped,
    and a ValueError is raised if ``max_attempts`` (default 3n+10) pass without n successes.
    """
    spec = task if isinstance(task, TaskSpec) else get_task(task)
    obs = obs_mode if isinstance(obs_mode, ObsConfig) else ObsConfig(mode=obs_mode)  # type: ignore[arg-type]
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be at least 1, got {n_episodes}")
    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    if label not in ("expert", "executed"):
        raise ValueError(f"label must be 'expert' or 'executed', got {label!r}")
    attempts_allowed = max_attempts if max_attempts is not None else 3 * n_episodes + 10
    if not 1 <= attempts_allowed <= DEMO_SEED_STRIDE:
        raise ValueError(f"max_attempts must be in [1, {DEMO_SEED_STRIDE}], got {attempts_allowed}")
    rng = np.random.default_rng([seed, 0xDE40])
    episodes: list[Episode] = []
    env = SimEnv(spec, obs, max_steps=max_steps)
    bar = progress_bar(total=n_episodes, desc=f"demos {spec.name}", unit="ep", disable=not progress)
    try:
        attempt = 0
        while len(episodes) < n_episodes:
            if attempt >= attempts_allowed:
                raise ValueError(
                    f"the {spec.name} expert succeeded in only {len(episodes)} of {attempt} attempts "
                    f"(action_noise={action_noise}); lower the noise or raise max_attempts"
                )
            episode = _record(
                env, spec, demo_seed(seed, attempt), rng, action_noise, steps_after_success, label
            )
            attempt += 1
            if episode is not None:
                episodes.append(episode)
                bar.update(1)
            bar.set_postfix(attempts=attempt)
    finally:
        bar.close()
        env.close()
    dataset = EpisodeDataset(schema=obs.schema, episodes=episodes, fps=DEMO_FPS)
    dataset.validate()
    return dataset


def _record(
    env: SimEnv,
    spec: TaskSpec,
    env_seed: int,
    rng: np.random.Generator,
    action_noise: float,
    steps_after_success: int,
    label: ActionLabel,
) -> Episode | None:
    """One noisy expert episode, or None if it never succeeded."""
    observation = env.reset(env_seed)
    states, actions = [], []
    images: dict[str, list[np.ndarray]] = {cam: [] for cam in env.obs.cameras if env.obs.mode == "rgb"}
    success_at: int | None = None
    while True:
        expert = env.expert_action()
        executed = np.clip(expert + rng.normal(0.0, action_noise, size=expert.shape), -1.0, 1.0)
        states.append(observation.state)
        actions.append(expert if label == "expert" else executed.astype(np.float32))
        for cam, frames in images.items():
            frames.append(observation.images[cam])
        step = env.step(executed)
        observation = step.observation
        if step.success and success_at is None:
            success_at = env.steps
        if success_at is not None and env.steps >= success_at + steps_after_success:
            break
        if step.truncated:
            break
    if success_at is None:
        return None
    return Episode(
        task=spec.instruction,
        state=np.stack(states).astype(np.float32),
        action=np.stack(actions).astype(np.float32),
        images={cam: np.stack(frames) for cam, frames in images.items()},
    )
