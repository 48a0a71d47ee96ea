"""The stage interface every continual-learning method shares, and the training loop the baselines use.

A method learns one stage at a time from that stage's demonstrations only (plus whatever it chose to
keep from earlier stages) and is then evaluated, without task ids, through a chunk provider.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from clare.data.episodes import EpisodeDataset
from clare.data.frames import ActionChunkFrames
from clare.policy.modeling import FlowMatchingPolicy
from clare.sim.rollout import ChunkProvider, PolicyChunks

ProgressFn = Callable[[str, int, int, float], None]  # (phase, step, total, loss), as run_stage reports
Batch = dict[str, Any]
LOSS_WINDOW = 20


@runtime_checkable
class ContinualMethod(Protocol):
    """What the benchmark runner needs from CLARE and from every baseline."""

    name: str

    def learn_stage(
        self, dataset: EpisodeDataset, stage_index: int, progress: ProgressFn | None = None
    ) -> dict[str, Any]:
        """Learn stage ``stage_index`` (1-based) from ``dataset``; JSON-ready facts about the stage,
        with at least ``params_added`` (parameters the deployed model grew by) and ``loss``."""
        ...

    def chunk_provider(self, seed: int = 0) -> ChunkProvider:
        """The current model as a reproducible, task-id-free chunk provider for evaluation."""
        ...

    def base_parameters(self) -> int:
        """Parameters of the pre-trained base the method started from."""
        ...


@dataclass
class TrainSettings:
    """Optimisation of one stage; the same for every baseline so they compare fairly."""

    steps: int = 300
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.steps <= 0 or self.batch_size <= 0:
            raise ValueError(f"steps ({self.steps}) and batch_size ({self.batch_size}) must be positive")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")


def merge_batches(first: Batch, second: Batch) -> Batch:
    """One batch of both: tensors concatenated along the batch axis, instruction lists joined."""
    if set(first) != set(second):
        raise ValueError(f"batches have different keys: {sorted(first)} vs {sorted(second)}")
    merged: Batch = {}
    for key, value in first.items():
        other = second[key]
        merged[key] = torch.cat([value, other]) if isinstance(value, torch.Tensor) else [*value, *other]
    return merged


class FrameSampler:
    """Uniform random training batches from one dataset's frames."""

    def __init__(self, dataset: EpisodeDataset, horizon: int, seed: int) -> None:
        self.frames = ActionChunkFrames(dataset, horizon)
        if len(self.frames) == 0:
            raise ValueError("the stage's dataset has no frames")
        self.rng = np.random.default_rng(seed)

    def __call__(self, size: int) -> Batch:
        return self.frames.batch(self.rng.integers(0, len(self.frames), size=size))


def train(
    policy: FlowMatchingPolicy,
    sample: Callable[[int], Batch],
    params: Sequence[nn.Parameter],
    settings: TrainSettings,
    progress: ProgressFn | None = None,
    phase: str = "train",
    penalty: Callable[[], torch.Tensor] | None = None,
    after_step: Callable[[], None] | None = None,
    steps: int | None = None,
) -> dict[str, float]:
    """AdamW with cosine decay on the flow loss (plus ``penalty``) over ``params`` only.

    ``after_step`` runs after every optimizer step (PackNet restores its frozen weights there).
    """
    total = settings.steps if steps is None else steps
    params = list(params)
    if not params:
        raise ValueError("nothing to train: no parameters given")
    chosen = {id(p) for p in params}
    saved = {id(p): p.requires_grad for p in policy.parameters()}
    for p in policy.parameters():
        p.requires_grad_(id(p) in chosen)
    optimizer = torch.optim.AdamW(params, lr=settings.lr, weight_decay=settings.weight_decay)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=total)
    generator = torch.Generator(device="cpu").manual_seed(settings.seed)
    losses: list[float] = []
    extra: list[float] = []
    began = time.perf_counter()
    policy.train()
    try:
        for step in range(1, total + 1):
            loss, _ = policy(sample(settings.batch_size), generator=generator)
            objective = loss
            if penalty is not None:
                term = penalty()
                extra.append(float(term.detach()))
                objective = loss + term
            optimizer.zero_grad(set_to_none=True)
            objective.backward()
            if settings.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, settings.grad_clip)
            optimizer.step()
            schedule.step()
            if after_step is not None:
                after_step()
            losses.append(float(loss.detach()))
            if progress is not None:
                progress(phase, step, total, losses[-1])
    finally:
        policy.eval()
        for p in policy.parameters():
            p.requires_grad_(saved[id(p)])
    info = {"loss": float(np.mean(losses[-LOSS_WINDOW:])), "train_seconds": time.perf_counter() - began}
    if extra:
        info["penalty"] = float(np.mean(extra[-LOSS_WINDOW:]))
    return info


def trainable_parameters(policy: FlowMatchingPolicy) -> list[nn.Parameter]:
    """The parameters pre-training left trainable (frozen encoders stay frozen)."""
    return [p for p in policy.parameters() if p.requires_grad]


class PolicyMethod:
    """Shared plumbing of the baselines that keep one FlowMatchingPolicy and change it in place."""

    name = "policy"

    def __init__(self, policy: FlowMatchingPolicy, settings: TrainSettings) -> None:
        self.policy = policy.eval()
        self.settings = settings
        self.params = trainable_parameters(policy)
        if not self.params:
            raise ValueError("the base policy has no trainable parameters")
        self._base_parameters = policy.num_parameters()

    def base_parameters(self) -> int:
        return self._base_parameters

    def chunk_provider(self, seed: int = 0) -> ChunkProvider:
        return PolicyChunks(self.policy, seed)

    def stage_settings(self, stage_index: int) -> TrainSettings:
        """The run's settings with a seed of its own per stage."""
        if stage_index < 1:
            raise ValueError(f"stages are numbered from 1, got {stage_index}")
        return replace(self.settings, seed=self.settings.seed * 1000 + stage_index)

    def sampler(self, dataset: EpisodeDataset, stage_index: int) -> FrameSampler:
        return FrameSampler(dataset, self.policy.config.chunk_size, self.stage_settings(stage_index).seed)
