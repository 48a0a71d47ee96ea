"""Simulator groups for batched rollouts: environments stepped in this process or in a spawned one.

This module imports no torch, so a spawned worker starts quickly; the policy stays in the parent.
"""

from __future__ import annotations

import contextlib
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np

from clare.sim.env import Observation, SimEnv
from clare.sim.tasks import ObsConfig


@dataclass(frozen=True)
class Job:
    job_id: int
    task: str
    seed: int


@dataclass
class _Outcome:
    observation: Observation | None  # None once the rollout has ended
    success: bool
    steps: int
    episode_return: float


class _EnvGroup:
    """Simulators of one process. Environments are cached per task and reused across rollouts,
    since building one costs far more than resetting it; at most ``capacity`` are kept."""

    def __init__(self, obs: ObsConfig, max_steps: int, capacity: int) -> None:
        self.obs = obs
        self.max_steps = max_steps
        self.capacity = capacity
        self.idle: dict[str, list[SimEnv]] = {}
        self.running: dict[int, SimEnv] = {}

    def round(self, starts: list[Job], actions: dict[int, np.ndarray]) -> dict[int, _Outcome]:
        outcomes: dict[int, _Outcome] = {}
        for job_id, chunk in actions.items():
            env = self.running[job_id]
            outcome = _Outcome(None, False, env.steps, env.episode_return)
            for index, action in enumerate(chunk):
                step = env.step(action, render=index == len(chunk) - 1)
                outcome = _Outcome(step.observation, step.success, env.steps, env.episode_return)
                if step.success or step.truncated:
                    outcome.observation = None
                    break
            if outcome.observation is None:
                self.idle.setdefault(env.task.name, []).append(self.running.pop(job_id))
            outcomes[job_id] = outcome
        for job in starts:
            env = self._acquire(job.task)
            self.running[job.job_id] = env
            outcomes[job.job_id] = _Outcome(env.reset(job.seed), False, 0, 0.0)
        return outcomes

    def _acquire(self, task: str) -> SimEnv:
        if self.idle.get(task):
            return self.idle[task].pop()
        cached = len(self.running) + sum(len(envs) for envs in self.idle.values())
        for envs in self.idle.values():
            while envs and cached >= self.capacity:
                envs.pop().close()
                cached -= 1
        return SimEnv(task, self.obs, self.max_steps)

    def close(self) -> None:
        for env in [*self.running.values(), *(e for envs in self.idle.values() for e in envs)]:
            env.close()
        self.running.clear()
        self.idle.clear()


def _serve(connection: Any, obs: ObsConfig, max_steps: int, capacity: int) -> None:
    """A worker process: answers rounds until told to stop; errors go back as their traceback."""
    group = _EnvGroup(obs, max_steps, capacity)
    try:
        while True:
            message = connection.recv()
            if message is None:
                break
            try:
                connection.send(("ok", group.round(*message)))
            except Exception:  # noqa: BLE001 - reported to the parent, which raises it
                connection.send(("error", traceback.format_exc()))
    finally:
        group.close()
        connection.close()


class RemoteGroup:
    def __init__(self, context: Any, obs: ObsConfig, max_steps: int, capacity: int) -> None:
        self._connection, child = context.Pipe()
        self._process = context.Process(target=_serve, args=(child, obs, max_steps, capacity), daemon=True)
        self._process.start()
        child.close()

    def send(self, starts: list[Job], actions: dict[int, np.ndarray]) -> None:
        self._connection.send((starts, actions))

    def receive(self) -> dict[int, _Outcome]:
        try:
            status, payload = self._connection.recv()
        except (EOFError, OSError) as error:
            self._process.join(timeout=5)
            raise RuntimeError(
                f"a rollout worker exited (exit code {self._process.exitcode}); scripts that use several "
                "workers must start them under `if __name__ == '__main__':`"
            ) from error
        if status == "error":
            raise RuntimeError(f"a rollout worker failed:\n{payload}")
        return payload

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):
            self._connection.send(None)
        self._process.join(timeout=10)
        if self._process.is_alive():
            self._process.terminate()
        self._connection.close()


class LocalGroup:
    def __init__(self, obs: ObsConfig, max_steps: int, capacity: int) -> None:
        self._group = _EnvGroup(obs, max_steps, capacity)
        self._pending: tuple[list[Job], dict[int, np.ndarray]] | None = None

    def send(self, starts: list[Job], actions: dict[int, np.ndarray]) -> None:
        self._pending = (starts, actions)

    def receive(self) -> dict[int, _Outcome]:
        assert self._pending is not None
        starts, actions = self._pending
        self._pending = None
        return self._group.round(starts, actions)

    def close(self) -> None:
        self._group.close()
