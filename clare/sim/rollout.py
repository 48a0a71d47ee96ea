"""Closed-loop evaluation of any action-chunk provider on fixed, seeded Meta-World configurations.

Rollouts are stepped in lock-step batches: every round, one provider call returns a chunk for every
running rollout (of every task being evaluated), and the first ``n_action_steps`` actions of each
chunk are executed (receding horizon). The simulators live in ``workers`` spawned processes (or in
this process when ``workers`` is 1), so the provider never has to be pickled and a policy is called
once per round for all rollouts, not once per rollout.

Evaluation is paired: an episode's environment is seeded from (run seed, task, episode) and every
chunk's flow noise from (run seed, task, episode, chunk), one seed per row of the provider's batch,
and providers compute each row as if it were alone (``padded``). So an episode does not depend on
what else shares its batch: the same model gives the same episodes of a task whether the task is
evaluated alone, after others, or with another number of simulators, and a model whose answers on
a task's observations did not change replays that task's episodes exactly.
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from clare.data.schema import STATE, TASK
from clare.progress import progress_bar
from clare.sim.env import Observation
from clare.sim.tasks import ACTION_DIM, MAX_EPISODE_STEPS, ObsConfig, TaskSpec, get_task
from clare.sim.workers import Job, LocalGroup, RemoteGroup

# batch -> (B, H, A) array or tensor, given one noise seed per row of the batch
ChunkProvider = Callable[[dict[str, Any], Sequence[int]], Any]
EVAL_SEED_BASE = 1_000_000_000  # evaluation seeds lie above every demonstration seed
EVAL_SEED_SPAN = 2**32 - EVAL_SEED_BASE  # Meta-World seeds are 32-bit
MAX_ROLLOUTS_PER_TASK = 1000
# Below this many rows the CPU's matrix kernels take another path, whose rounding differs in the last
# bits from a larger batch's, and several threads split a product by the batch's size; a closed loop
# amplifies such a difference into another episode. Providers therefore compute at least this many
# rows on one thread (``padded``), which makes every row's answer independent of the batch it shares
# (checked by tests/test_paired_evaluation.py).
MIN_ROWS = 8


def _hash(*parts: object) -> int:
    digest = hashlib.sha256("/".join(str(part) for part in parts).encode()).digest()
    return int.from_bytes(digest[:8], "little")


def evaluation_seeds(task: TaskSpec | str, n: int, seed: int = 0) -> list[int]:
    """The environment seeds of a task's ``n`` evaluation episodes under run seed ``seed``: the same
    every run, distinct per task and run seed, and above every demonstration seed."""
    spec = task if isinstance(task, TaskSpec) else get_task(task)
    if not 1 <= n <= MAX_ROLLOUTS_PER_TASK:
        raise ValueError(f"number of rollouts must be in [1, {MAX_ROLLOUTS_PER_TASK}], got {n}")
    return [EVAL_SEED_BASE + _hash("episode", seed, spec.name, i) % EVAL_SEED_SPAN for i in range(n)]


def noise_seed(seed: int, task: str, episode_seed: int, chunk: int) -> int:
    """The flow-noise seed of chunk ``chunk`` of one episode (its environment seed names it)."""
    return _hash("noise", seed, task, episode_seed, chunk) >> 1  # torch seeds are below 2**63


@contextmanager
def one_thread() -> Iterator[None]:
    """torch's intra-op threads set to one for the block, and back after it."""
    before = torch.get_num_threads()
    if before == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def padded(
    predict: Callable[[dict[str, Any], list[int]], Any], batch: dict[str, Any], seeds: Sequence[int]
) -> Any:
    """``predict(batch, seeds)`` on one thread and on at least MIN_ROWS rows (the first row repeated):
    its output for the padded batch, whose first ``len(seeds)`` rows are the batch's own."""
    rows = len(seeds)
    if rows < MIN_ROWS:
        extra = MIN_ROWS - rows
        grown: dict[str, Any] = {}
        for key, value in batch.items():
            if isinstance(value, torch.Tensor):
                grown[key] = torch.cat([value, value[:1].expand(extra, *value.shape[1:])])
            else:
                grown[key] = [*value, *[value[0]] * extra]
        batch, seeds = grown, [*seeds, *[seeds[0]] * extra]
    with one_thread():
        return predict(batch, list(seeds))


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    episode_return: float


@dataclass
class TaskResult:
    """The rollouts of one task; ``success_rate`` is in [0, 1]."""

    task: str
    success_rate: float
    episodes: list[EpisodeResult]

    @property
    def mean_return(self) -> float:
        return float(np.mean([episode.episode_return for episode in self.episodes]))

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "mean_return": self.mean_return}


class PolicyChunks:
    """A policy's ``predict_action_chunk(batch, seeds=...)`` as a chunk provider, each row computed as
    if it were alone."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def __call__(self, batch: dict[str, Any], seeds: Sequence[int]) -> Any:
        chunk = padded(lambda b, s: self.policy.predict_action_chunk(b, seeds=s), batch, seeds)
        return chunk[: len(seeds)]


class Evaluator:
    """Keeps simulator processes (and their cached environments) alive across evaluations.

    ``max_envs`` bounds the rollouts stepped at once, which bounds the provider's batch size and the
    memory held by simulators (about 25 MB each).
    """

    def __init__(
        self,
        obs: ObsConfig | str = "state",
        workers: int = 1,
        max_envs: int = 64,
        max_steps: int = MAX_EPISODE_STEPS,
    ) -> None:
        self.obs = obs if isinstance(obs, ObsConfig) else ObsConfig(mode=obs)  # type: ignore[arg-type]
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        if max_envs < workers:
            raise ValueError(f"max_envs ({max_envs}) must be at least workers ({workers})")
        if not 1 <= max_steps <= MAX_EPISODE_STEPS:
            raise ValueError(f"max_steps must be in [1, {MAX_EPISODE_STEPS}], got {max_steps}")
        self.max_steps = max_steps
        self.per_group = max_envs // workers
        if workers == 1:
            self._groups: list[Any] = [LocalGroup(self.obs, max_steps, self.per_group)]
        else:
            context = mp.get_context("spawn")
            self._groups = [RemoteGroup(context, self.obs, max_steps, self.per_group) for _ in range(workers)]

    def __enter__(self) -> Evaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for group in self._groups:
            group.close()
        self._groups = []

    def evaluate(
        self,
        chunk_provider: ChunkProvider,
        tasks: Sequence[TaskSpec | str],
        n_rollouts: int = 20,
        seeds: Sequence[int] | None = None,
        n_action_steps: int = 8,
        progress: bool = True,
        seed: int = 0,
    ) -> dict[str, TaskResult]:
        """Roll out ``chunk_provider`` on every task; each task on the environment seeds ``seeds`` or
        on its evaluation seeds under run seed ``seed``, with the noise seeds of ``noise_seed``.

        A provider with a ``reset()`` method (a policy's action queue) is reset first, so repeated
        evaluations of one provider are alike.
        """
        if not self._groups:
            raise RuntimeError("this Evaluator is closed")
        if n_action_steps < 1:
            raise ValueError(f"n_action_steps must be at least 1, got {n_action_steps}")
        specs = [task if isinstance(task, TaskSpec) else get_task(task) for task in tasks]
        if not specs:
            raise ValueError("no tasks to evaluate")
        if len({spec.name for spec in specs}) != len(specs):
            raise ValueError("a task is listed twice")
        jobs: list[Job] = []
        for spec in specs:
            task_seeds = list(seeds) if seeds is not None else evaluation_seeds(spec, n_rollouts, seed)
            if not task_seeds:
                raise ValueError("no evaluation seeds given")
            first = len(jobs)
            jobs.extend(Job(first + i, spec.name, int(env_seed)) for i, env_seed in enumerate(task_seeds))
        pending = [deque(jobs[g :: len(self._groups)]) for g in range(len(self._groups))]
        results: dict[int, EpisodeResult] = {}
        running: dict[int, Observation] = {}
        owner: dict[int, int] = {}
        actions: list[dict[int, np.ndarray]] = [{} for _ in self._groups]
        job_by_id = {job.job_id: job for job in jobs}
        chunks = dict.fromkeys(job_by_id, 0)  # chunks each rollout has asked for so far
        instruction = {spec.name: spec.instruction for spec in specs}
        if callable(getattr(chunk_provider, "reset", None)):
            chunk_provider.reset()  # type: ignore[attr-defined]
        bar = progress_bar(total=len(jobs), desc="rollouts", unit="ep", disable=not progress)
        try:
            while True:
                for g, group in enumerate(self._groups):
                    starts = []
                    busy = sum(1 for job_id in running if owner[job_id] == g)
                    while pending[g] and busy + len(starts) < self.per_group:
                        starts.append(pending[g].popleft())
                    for job in starts:
                        owner[job.job_id] = g
                    group.send(starts, actions[g])
                for group in self._groups:
                    for job_id, outcome in group.receive().items():
                        if outcome.observation is None:
                            running.pop(job_id, None)
                            results[job_id] = EpisodeResult(
                                job_by_id[job_id].seed, outcome.success, outcome.steps, outcome.episode_return
                            )
                            bar.set_postfix(success=sum(r.success for r in results.values()), refresh=False)
                            bar.update(1)
                        else:
                            running[job_id] = outcome.observation
                if not running:
                    if not any(pending):
                        break
                    actions = [{} for _ in self._groups]  # a whole round ended together; start the next
                    continue
                order = sorted(running)
                batch = _batch(
                    [running[j] for j in order], [instruction[job_by_id[j].task] for j in order], self.obs
                )
                noise = [noise_seed(seed, job_by_id[j].task, job_by_id[j].seed, chunks[j]) for j in order]
                for job_id in order:
                    chunks[job_id] += 1
                chunk = _check_chunk(chunk_provider(batch, noise), len(order))[:, :n_action_steps]
                actions = [{} for _ in self._groups]
                for row, job_id in enumerate(order):
                    actions[owner[job_id]][job_id] = chunk[row]
        except BaseException:
            self.close()  # workers may be mid-round; they cannot be reused
            raise
        finally:
            bar.close()
        by_task: dict[str, TaskResult] = {}
        for spec in specs:
            episodes = [results[job.job_id] for job in jobs if job.task == spec.name]
            rate = float(np.mean([episode.success for episode in episodes]))
            by_task[spec.name] = TaskResult(spec.name, rate, episodes)
        return by_task


def evaluate(
    chunk_provider: ChunkProvider,
    task: TaskSpec | str,
    n_rollouts: int = 20,
    obs_mode: ObsConfig | str = "state",
    seeds: Sequence[int] | None = None,
    n_action_steps: int = 8,
    workers: int = 1,
    max_envs: int = 64,
    max_steps: int = MAX_EPISODE_STEPS,
    progress: bool = True,
    seed: int = 0,
) -> TaskResult:
    """Success rate of ``chunk_provider`` on one task (see Evaluator to evaluate several at once)."""
    with Evaluator(obs_mode, workers=workers, max_envs=max_envs, max_steps=max_steps) as evaluator:
        results = evaluator.evaluate(
            chunk_provider, [task], n_rollouts, seeds, n_action_steps, progress, seed=seed
        )
    return next(iter(results.values()))


def _batch(observations: list[Observation], instructions: list[str], obs: ObsConfig) -> dict[str, Any]:
    """The policy batch format of docs/architecture.md, as CPU tensors."""
    batch: dict[str, Any] = {
        STATE: torch.from_numpy(np.stack([o.state for o in observations]).astype(np.float32)),
        TASK: instructions,
    }
    if obs.mode == "rgb":
        schema = obs.schema
        for cam in obs.cameras:
            batch[schema.image_key(cam)] = torch.from_numpy(np.stack([o.images[cam] for o in observations]))
    return batch


def _check_chunk(chunk: Any, batch_size: int) -> np.ndarray:
    if isinstance(chunk, torch.Tensor):
        chunk = chunk.detach().cpu().numpy()
    array = np.asarray(chunk, dtype=np.float64)
    if array.ndim != 3 or array.shape[0] != batch_size or array.shape[2] != ACTION_DIM:
        raise ValueError(
            f"the chunk provider must return shape (batch={batch_size}, horizon, {ACTION_DIM}), "
            f"got {tuple(array.shape)}"
        )
    if array.shape[1] < 1:
        raise ValueError("the chunk provider returned an empty action chunk (horizon 0)")
    if not np.isfinite(array).all():
        raise ValueError("the chunk provider returned NaN or inf actions")
    return array
