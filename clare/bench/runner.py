"""One continual-learning benchmark run: demonstrations, a pre-trained base, the sequence stage by
stage, and after every stage an evaluation of every task seen so far.

Before the first stage every task of the sequence is evaluated on the base (stage 0, the zero-shot
row). Evaluation is paired (``clare.sim.rollout``): a run seed fixes every episode's environment and
noise, so a model whose answers on a task did not change replays its episodes exactly; CLARE's cells
record whether the task's routing changed since the previous stage, so its forgetting splits into
what routing changes caused and the rest.

Demonstrations and pre-trained bases are cached on disk (keyed by everything that shapes them), so
the methods and seeds of one benchmark share them and a rerun skips straight to the stages. The
result is the JSON ``clare.bench.report`` reads.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from clare.baselines import METHODS, MethodSettings, make_method, method_label
from clare.bench.machine import this_machine
from clare.bench.metrics import all_metrics, compute
from clare.bench.state import RunState
from clare.data.episodes import EpisodeDataset
from clare.data.frames import ActionChunkFrames
from clare.data.lerobot import read_lerobot, write_lerobot
from clare.policy import FlowMatchingPolicy, NormalizationStats, PolicyConfig
from clare.policy.datasets import concatenate
from clare.policy.training import TrainConfig, Trainer, last_checkpoint
from clare.progress import TqdmProgress
from clare.sim.demos import generate_demos
from clare.sim.rollout import EpisodeResult, Evaluator, TaskResult
from clare.sim.tasks import GOAL_MODES, MAX_EPISODE_STEPS, ObsConfig, get_sequence, get_task

DEFAULT_CACHE = Path(".clare") / "bench"
Log = Callable[[str], None]


@dataclass
class RunConfig:
    """Everything one benchmark run depends on; it is stored in the results file as ``config``."""

    method: str
    sequence: str = "cw10"
    obs: str = "state"
    goal: str = "visible"  # "hidden": the state's goal position zeroed (ObsConfig.goal)
    cameras: list[str] = field(default_factory=lambda: ["corner3"])  # rgb only
    image_size: int = 64  # rgb only: square images of this many pixels
    replay_episodes: int | None = None  # er_bounded only: demonstrations kept per earlier task
    config: str = "small"
    stages: int | None = None  # the first N tasks of the sequence (all when None)
    steps: int = 300  # optimisation steps per stage
    rollouts: int = 20  # evaluation rollouts per task and stage
    seed: int = 0
    episodes: int = 20  # demonstrations per sequence task
    pretrain_tasks: str = "pretrain"
    pretrain_episodes: int = 10  # demonstrations per pre-training task
    pretrain_steps: int = 2000
    pretrain_batch: int = 64
    batch_size: int = 32
    base: str | None = None  # a saved FlowMatchingPolicy instead of pre-training one
    max_steps: int = MAX_EPISODE_STEPS  # evaluation episode length
    workers: int = 1
    text_encoder: str = "auto"
    cache: str = str(DEFAULT_CACHE)
    oracle: bool = False  # CLARE only: evaluate again with oracle routing, to price misrouting
    clare: dict[str, Any] = field(default_factory=dict)  # CLARE only: ClareConfig fields to change
    device: str = "cpu"  # where training and inference run ("cuda" for a GPU)
    tasks: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        problems = []
        if self.method not in METHODS:
            problems.append(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.obs not in ("state", "rgb"):
            problems.append(f"obs must be state or rgb, got {self.obs!r}")
        if self.goal not in GOAL_MODES:
            problems.append(f"goal must be one of {', '.join(GOAL_MODES)}, got {self.goal!r}")
        if self.replay_episodes is not None and self.method != "er_bounded":
            problems.append(f"replay_episodes applies to er_bounded only, not {self.method}")
        if self.replay_episodes is not None and self.replay_episodes < 1:
            problems.append(f"replay_episodes must be at least 1, got {self.replay_episodes}")
        for name in ("steps", "rollouts", "episodes", "pretrain_episodes", "pretrain_steps", "batch_size"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.stages is not None and self.stages < 1:
            problems.append(f"stages must be at least 1, got {self.stages}")
        if not 0 <= self.seed < 1000:
            problems.append(f"seed must be in [0, 1000), got {self.seed}")
        if not 1 <= self.max_steps <= MAX_EPISODE_STEPS:
            problems.append(f"max_steps must be in [1, {MAX_EPISODE_STEPS}], got {self.max_steps}")
        if self.workers < 0:
            problems.append(f"workers must be at least 1 (or 0 for one per CPU core), got {self.workers}")
        if self.oracle and self.method != "clare":
            problems.append(f"oracle routing is CLARE's; {self.method} has no router")
        if self.clare and self.method != "clare":
            problems.append(f"CLARE configuration overrides apply to clare only, not {self.method}")
        if self.device != "cpu" and not self.device.startswith("cuda"):
            problems.append(f"device must be cpu or cuda[:N], got {self.device!r}")
        if problems:
            raise ValueError("invalid benchmark run: " + "; ".join(problems))
        self.cameras = list(self.cameras)
        self.observation()  # checks the cameras and the image size
        tasks = [task.name for task in get_sequence(self.sequence)]
        if self.stages is not None:
            if self.stages > len(tasks):
                raise ValueError(
                    f"--stages {self.stages}: the sequence {self.sequence!r} has {len(tasks)} tasks"
                )
            tasks = tasks[: self.stages]
        pretrain = {task.name for task in get_sequence(self.pretrain_tasks)}
        overlap = sorted(pretrain & set(tasks))
        if overlap and self.base is None:
            raise ValueError(f"pre-training tasks must lie outside the sequence; both hold {overlap}")
        self.tasks = tasks

    def observation(self) -> ObsConfig:
        """What the run's policies observe."""
        return ObsConfig(
            mode=self.obs,  # type: ignore[arg-type]
            cameras=tuple(self.cameras),
            image_size=(self.image_size, self.image_size),
            goal=self.goal,  # type: ignore[arg-type]
        )

    @property
    def label(self) -> str:
        """The method as reports name it (``method_label``)."""
        return method_label(self.method, self.replay_episodes)


def _key(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:12]


def cached_demos(
    task: str, obs: ObsConfig, seed: int, episodes: int, cache: Path, log: Log = print
) -> EpisodeDataset:
    """Scripted demonstrations from the cache, generated and written there the first time."""
    path = cache / "demos" / f"{task}-{obs.mode}-s{seed}-e{episodes}-{_key(asdict(obs))}"
    if (path / "meta" / "info.json").is_file():
        return read_lerobot(path)
    log(f"generating {episodes} demonstrations of {task} ({obs.mode}, seed {seed}) into {path}")
    dataset = generate_demos(task, episodes, obs, seed=seed)
    try:
        write_lerobot(dataset, path)
    except OSError:
        # Runs sharing a cache may generate the same demonstrations at once (they are a function of
        # the key); the one that moved its copy into place first wins and the others read it.
        if not (path / "meta" / "info.json").is_file():
            raise
        log(f"another run wrote {path} meanwhile; reading that copy")
        return read_lerobot(path)
    return dataset


def pretrained_base(run: RunConfig, obs: ObsConfig, log: Log = print) -> tuple[FlowMatchingPolicy, str]:
    """The base policy for ``run``: loaded from ``run.base``, from the cache, or pre-trained into it."""
    if run.base is not None:
        policy = FlowMatchingPolicy.from_pretrained(run.base)
        if policy.config.schema != obs.schema:
            raise ValueError(
                f"--base {run.base} has schema {policy.config.schema}, the run needs {obs.schema}"
            )
        return policy, str(run.base)
    cache = Path(run.cache)
    tasks = [task.name for task in get_sequence(run.pretrain_tasks)]
    key = _key(
        run.config,
        asdict(obs),
        run.seed,
        run.pretrain_steps,
        run.pretrain_episodes,
        run.pretrain_batch,
        tasks,
        run.text_encoder,
    )
    path = cache / "bases" / f"{run.config}-{obs.mode}-s{run.seed}-p{run.pretrain_steps}-{key}"
    if (path / "model.safetensors").is_file() and (path / "config.json").is_file():
        return FlowMatchingPolicy.from_pretrained(path), str(path)
    datasets = [cached_demos(task, obs, run.seed, run.pretrain_episodes, cache, log) for task in tasks]
    dataset = concatenate(datasets)
    config = PolicyConfig.preset(run.config, obs.schema, text_encoder=run.text_encoder)
    torch.manual_seed(run.seed)
    policy = FlowMatchingPolicy(config, NormalizationStats.from_dataset(dataset))
    log(
        f"pre-training a {run.config} base ({policy.num_parameters():,} parameters) on {len(tasks)} tasks, "
        f"{dataset.num_frames} frames, {run.pretrain_steps} steps, into {path}"
    )
    train = TrainConfig(
        steps=run.pretrain_steps,
        batch_size=run.pretrain_batch,
        seed=run.seed,
        warmup_steps=min(100, max(1, run.pretrain_steps // 10)),
        checkpoint_every=max(1, min(500, run.pretrain_steps)),
    )
    frames = ActionChunkFrames(dataset, config.chunk_size)
    if last_checkpoint(path) is not None:
        trainer = Trainer.resume(path, frames, train)
        log(f"resuming the interrupted pre-training in {path} from step {trainer.step}")
    else:
        trainer = Trainer(policy, frames, train, path)
    trainer.run(progress=True, description="pretrain")
    trainer.finish()
    return FlowMatchingPolicy.from_pretrained(path), str(path)


# Fields of RunConfig that do not change what a run computes: a resumed run may differ in them.
VOLATILE_FIELDS = ("workers", "cache")


def run_benchmark(
    run: RunConfig,
    log: Log = print,
    progress: bool = True,
    on_stage: Callable[[dict[str, Any]], None] | None = None,
    state_dir: Path | None = None,
) -> dict[str, Any]:
    """Evaluate the base on every task (stage 0), then learn ``run.tasks`` one stage at a time and
    evaluate all tasks seen after each; the results dict.

    ``on_stage`` gets, after every stage, the results of the stages done so far (a complete results
    file of that shorter sequence, with ``complete`` false until the last stage). With ``state_dir``
    the run saves everything it has learned after each stage there, and a run started with the same
    configuration and ``state_dir`` continues after the last saved stage, giving the numbers an
    uninterrupted run gives.
    """
    if run.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {run.device}: no CUDA device is available here")
    torch.manual_seed(run.seed)
    obs = run.observation()
    cache = Path(run.cache)
    datasets = [cached_demos(task, obs, run.seed, run.episodes, cache, log) for task in run.tasks]
    base, base_source = pretrained_base(run, obs, log)
    base = base.to(run.device)
    torch.manual_seed(run.seed)  # pre-training here, or a cache hit, must not shift the stages' randomness
    settings = MethodSettings(run.steps, run.seed, run.batch_size, run.clare, run.replay_episodes)
    method = make_method(run.method, base, settings)
    n = len(run.tasks)
    record = _Record(run, base_source, method.base_parameters(), n)
    fingerprint = {k: v for k, v in asdict(run).items() if k not in VOLATILE_FIELDS}
    state = RunState(state_dir, fingerprint) if state_dir is not None else None
    first = 0
    if state is not None:
        done = state.last_stage()
        if done is not None:
            saved = state.load(done, method, datasets[:done])
            record.restore(saved, resumed_at=done + 1)
            first = done + 1
            log(f"resuming {run.method} after stage {done} of {n} from {state_dir}")
    evaluates = getattr(method, "evaluates", "all")
    current_only = evaluates == "current"
    workers = run.workers or os.cpu_count() or 1
    with Evaluator(obs, workers=workers, max_steps=run.max_steps) as evaluator:

        def evaluate(provider: Any, tasks: list[str]) -> dict[str, Any]:
            return evaluator.evaluate(
                provider, tasks, n_rollouts=run.rollouts, progress=progress, seed=run.seed
            )

        stages = tqdm(
            range(first, n + 1),
            desc=f"{run.method} stages",
            unit="stage",
            disable=not progress,
            initial=first,
            total=n + 1,
        )
        for stage in stages:
            if stage == 0:
                began = time.perf_counter()
                record.add_zero_shot(
                    evaluate(method.chunk_provider(), run.tasks), time.perf_counter() - began
                )
                if state is not None:
                    state.save(0, method, record.state())
                log(json.dumps({"stage": 0, "zero_shot": record.zero_shot}))
                continue
            task = run.tasks[stage - 1]
            stages.set_postfix(task=task)
            began = time.perf_counter()
            bar = TqdmProgress(f"stage {stage} {task}", disable=not progress)
            try:
                info = method.learn_stage(datasets[stage - 1], stage, bar)
            finally:
                bar.close()
            trained = time.perf_counter()
            provider = method.chunk_provider()
            evaluated = [task] if current_only else run.tasks[:stage]
            # a method that never changes the base replays stage 0's episodes exactly (paired evaluation)
            results = (
                record.zero_shot_results(evaluated) if evaluates == "once" else evaluate(provider, evaluated)
            )
            done = time.perf_counter()
            counts = (provider.correct, provider.total) if hasattr(provider, "routing_accuracy") else None
            if hasattr(provider, "layer_accuracy"):
                info = {**info, "routing_accuracy_per_layer": provider.layer_accuracy}
            if hasattr(provider, "routing_digest"):
                info = {
                    **info,
                    "routing_digest": {
                        name: provider.routing_digest(get_task(name).instruction) for name in evaluated
                    },
                }
            if run.oracle:
                oracle = evaluate(method.oracle_provider(), run.tasks[:stage])
                info = {**info, "oracle_success": {k: v.success_rate for k, v in oracle.items()}}
            record.add(stage, info, results, counts, trained - began, done - trained)
            if state is not None:
                state.save(stage, method, record.state())
            log(json.dumps(record.summary_line()))
            if on_stage is not None:
                on_stage(record.results())
    return record.results()


def oracle_matrix(tasks: list[str], stages: list[dict[str, Any]]) -> list[list[float | None]] | None:
    """r[n][m] under oracle routing, from the stages' ``oracle_success``; None if a stage lacks it."""
    if not stages or any("oracle_success" not in stage for stage in stages):
        return None
    k = len(stages)
    return [[None if m < n else stages[m]["oracle_success"][tasks[n]] for m in range(k)] for n in range(k)]


class _Record:
    """What the stages done so far measured, and the results file they make."""

    def __init__(self, run: RunConfig, base_source: str, params_base: int, n: int) -> None:
        self.run = run
        self.base_source = base_source
        self.params_base = params_base
        self.matrix: list[list[float | None]] = [[None] * n for _ in range(n)]
        self.stages: list[dict[str, Any]] = []
        self.train_time: list[float] = []
        self.eval_time: list[float] = []
        self.routing_counts: list[tuple[int, int] | None] = []
        self.resumed_at: list[int] = []  # stages a resumed run started from
        self.zero_shot: dict[str, float] = {}  # stage 0: the base on every task
        self.zero_shot_episodes: dict[str, str] = {}  # and the digests of its episodes
        self.zero_shot_time = 0.0
        self.zero_shot_detail: dict[str, dict[str, Any]] = {}  # its TaskResults, for methods that replay it
        self.zero_shot_machine: dict[str, Any] | None = None  # the kind of CPU that ran it

    def state(self) -> dict[str, Any]:
        """What ``restore`` needs to continue this record (JSON-ready)."""
        return {
            "zero_shot": self.zero_shot,
            "zero_shot_episodes": self.zero_shot_episodes,
            "zero_shot_time": self.zero_shot_time,
            "zero_shot_detail": self.zero_shot_detail,
            "zero_shot_machine": self.zero_shot_machine,
            "matrix": self.matrix,
            "stages": self.stages,
            "train_time": self.train_time,
            "eval_time": self.eval_time,
            "routing_counts": [list(c) if c else None for c in self.routing_counts],
            "resumed_at": self.resumed_at,
        }

    def restore(self, state: dict[str, Any], resumed_at: int) -> None:
        self.zero_shot = dict(state["zero_shot"])
        self.zero_shot_episodes = dict(state["zero_shot_episodes"])
        self.zero_shot_time = float(state["zero_shot_time"])
        self.zero_shot_detail = dict(state["zero_shot_detail"])
        self.zero_shot_machine = state.get("zero_shot_machine")  # absent from states saved before it was kept
        self.matrix = [list(row) for row in state["matrix"]]
        self.stages = list(state["stages"])
        self.train_time = list(state["train_time"])
        self.eval_time = list(state["eval_time"])
        self.routing_counts = [tuple(c) if c else None for c in state["routing_counts"]]  # type: ignore[misc]
        self.resumed_at = [*state["resumed_at"], resumed_at]

    def add_zero_shot(self, results: dict[str, TaskResult], seconds: float) -> None:
        self.zero_shot = {name: result.success_rate for name, result in results.items()}
        self.zero_shot_episodes = {name: episode_digest(result) for name, result in results.items()}
        self.zero_shot_time = seconds
        self.zero_shot_detail = {
            name: {"success_rate": result.success_rate, "episodes": [asdict(e) for e in result.episodes]}
            for name, result in results.items()
        }
        self.zero_shot_machine = this_machine().to_dict()

    def zero_shot_results(self, tasks: list[str]) -> dict[str, TaskResult]:
        """Stage 0's results of ``tasks``, for a method that evaluates once (the base unchanged)."""
        return {
            name: TaskResult(
                name,
                self.zero_shot_detail[name]["success_rate"],
                [EpisodeResult(**e) for e in self.zero_shot_detail[name]["episodes"]],
            )
            for name in tasks
        }

    def add(
        self,
        stage: int,
        info: dict[str, Any],
        results: dict[str, Any],
        counts: tuple[int, int] | None,
        train_seconds: float,
        eval_seconds: float,
    ) -> None:
        for row, name in enumerate(self.run.tasks[:stage]):
            if name in results:
                self.matrix[row][stage - 1] = results[name].success_rate
        self.routing_counts.append(counts)
        self.train_time.append(train_seconds)
        self.eval_time.append(eval_seconds)
        self.stages.append(
            {
                "stage": stage,
                "task": self.run.tasks[stage - 1],
                **info,
                "success": {k: v.success_rate for k, v in results.items()},
                "rollouts": {k: len(v.episodes) for k, v in results.items()},
                "mean_return": {k: v.mean_return for k, v in results.items()},
                "episode_digest": {k: episode_digest(v) for k, v in results.items()},
                "machine": this_machine().to_dict(),
            }
        )

    def replayed(self) -> list[list[bool | None]]:
        """Per cell (n, m > n), whether task n's episodes at stage m were exactly those of stage m-1."""
        k = len(self.stages)
        same: list[list[bool | None]] = [[None] * k for _ in range(k)]
        for n, task in enumerate(self.run.tasks[:k]):
            for m in range(n + 1, k):
                before = self.stages[m - 1]["episode_digest"].get(task)
                after = self.stages[m]["episode_digest"].get(task)
                same[n][m] = None if before is None or after is None else before == after
        return same

    def routing_changed(self) -> list[list[bool | None]] | None:
        """Per cell (n, m > n), whether task n's routing differed from stage m-1's; None for a method
        without a router. The cell where a task is learned has no earlier routing (None)."""
        if not self.stages or any("routing_digest" not in info for info in self.stages):
            return None
        k = len(self.stages)
        changed: list[list[bool | None]] = [[None] * k for _ in range(k)]
        for n, task in enumerate(self.run.tasks[:k]):
            for m in range(n + 1, k):
                before = self.stages[m - 1]["routing_digest"].get(task)
                after = self.stages[m]["routing_digest"].get(task)
                changed[n][m] = None if before is None or after is None else before != after
        return changed

    def machine_changes(self) -> list[int]:
        """The stages run on another kind of CPU than the step before (stage 1: than stage 0), where
        both record theirs: there a model that did not change need not replay its episodes exactly."""
        keys = [None if self.zero_shot_machine is None else self.zero_shot_machine["key"]]
        keys += [info["machine"]["key"] if "machine" in info else None for info in self.stages]
        return [
            m for m in range(1, len(keys)) if None not in (keys[m - 1], keys[m]) and keys[m - 1] != keys[m]
        ]

    def summary_line(self) -> dict[str, Any]:
        k = len(self.stages)
        counts = self.routing_counts[-1]
        return {
            "stage": k,
            "task": self.run.tasks[k - 1],
            "success": [self.matrix[r][k - 1] for r in range(k)],
            "train_s": round(self.train_time[-1], 1),
            "eval_s": round(self.eval_time[-1], 1),
            "routing_accuracy": counts[0] / counts[1] if counts and counts[1] else None,
            "loss": self.stages[-1].get("loss"),
            **(
                {"oracle_success": self.stages[-1]["oracle_success"]}
                if "oracle_success" in self.stages[-1]
                else {}
            ),
        }

    def _oracle(self) -> dict[str, Any]:
        oracle = oracle_matrix(self.run.tasks, self.stages)
        if oracle is None:
            return {}
        return {"oracle_matrix": oracle, "oracle_metrics": compute(oracle).to_dict()}

    def _metrics(self, matrix: list[list[float | None]]) -> dict[str, Any]:
        if any(value is None for n, row in enumerate(matrix) for value in row[n:]):
            # evaluated on the current task only (the per-task reference): forward transfer alone
            diagonal = [row[n] for n, row in enumerate(matrix)]
            return {
                "auc": None,
                "fwt": sum(diagonal) / len(diagonal),
                "nbt": None,
                "forgetting": None,
                "drops": None,
                "nbt_by_routing": None,
            }
        return all_metrics(matrix, self.routing_changed())

    def results(self) -> dict[str, Any]:
        k = len(self.stages)
        matrix = [row[:k] for row in self.matrix[:k]]
        counted = [c for c in self.routing_counts if c is not None]
        correct, total = sum(c for c, _ in counted), sum(t for _, t in counted)
        return {
            "method": self.run.method,
            "label": self.run.label,
            "config": {**asdict(self.run), "base": self.base_source},
            "seed": self.run.seed,
            "tasks": list(self.run.tasks[:k]),
            "complete": k == len(self.run.tasks),
            "resumed_at_stages": list(self.resumed_at),
            "paired": True,
            "zero_shot": dict(self.zero_shot),
            "zero_shot_episode_digest": dict(self.zero_shot_episodes),
            "zero_shot_time": self.zero_shot_time,
            "zero_shot_machine": self.zero_shot_machine,
            "matrix": matrix,
            "rollouts_matrix": [
                [None if m < n else self.stages[m]["rollouts"].get(task) for m in range(k)]
                for n, task in enumerate(self.run.tasks[:k])
            ],
            "routing_changed": self.routing_changed(),
            "episodes_replayed": self.replayed(),
            "machine_changed_at_stages": self.machine_changes(),
            **self._metrics(matrix),
            "routing_accuracy": correct / total if total else None,
            "routing_accuracy_per_stage": [c[0] / c[1] if c and c[1] else None for c in self.routing_counts],
            "routing_counts_per_stage": [list(c) if c else None for c in self.routing_counts],
            "params_base": self.params_base,
            "params_added_per_stage": [int(info["params_added"]) for info in self.stages],
            "samples_per_second_per_stage": [info.get("samples_per_second") for info in self.stages],
            "wall_time_per_stage": [t + e for t, e in zip(self.train_time, self.eval_time, strict=True)],
            "train_time_per_stage": list(self.train_time),
            "eval_time_per_stage": list(self.eval_time),
            **self._oracle(),
            "stages": list(self.stages),
            "environment": {
                "torch": torch.__version__,
                "threads": torch.get_num_threads(),
                "python": platform.python_version(),
                "cpus": os.cpu_count(),
                "device": self.run.device,
                "device_name": torch.cuda.get_device_name(self.run.device)
                if self.run.device.startswith("cuda")
                else platform.processor() or platform.machine(),
                "machine": this_machine().to_dict(),
            },
        }


def episode_digest(result: TaskResult) -> str:
    """A digest of a task's episodes (seed, success, steps, return): equal digests, identical episodes."""
    episodes = [(e.seed, e.success, e.steps, e.episode_return.hex()) for e in result.episodes]
    return hashlib.sha256(repr(episodes).encode()).hexdigest()[:16]


def write_results(results: dict[str, Any], out: Path) -> Path:
    """Write the results JSON in one step: the file is complete or absent."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", dir=out.parent)
    try:
        with os.fdopen(fd, "w") as handle:
            json.dump(results, handle, indent=2)
        os.chmod(tmp, 0o644)  # readable like any other output (mkstemp makes it private)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out
