"""The stage interface every continual-learning method shares, and the training loop the baselines use.

A method learns one stage at a time from that stage's demonstrations only (plus whatever it chose to
keep from earlier stages) and is then evaluated, without task ids, through a chunk provider.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from clare.data.episodes import EpisodeDataset
from clare.data.frames import ActionChunkFrames
from clare.finetune import Batch, TrainSettings
from clare.policy.modeling import FlowMatchingPolicy
from clare.progress import ProgressFn
from clare.sim.rollout import ChunkProvider, PolicyChunks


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

    def chunk_provider(self) -> ChunkProvider:
        """The current model as a task-id-free chunk provider for (paired) evaluation."""
        ...

    def base_parameters(self) -> int:
        """Parameters of the pre-trained base the method started from."""
        ...

    def save_state(self, directory: Path) -> None:
        """Everything learned so far (model and memory), so ``load_state`` continues exactly here."""
        ...

    def load_state(self, directory: Path, datasets: Sequence[EpisodeDataset]) -> None:
        """Become the method as ``save_state`` left it after the stages whose data is ``datasets``."""
        ...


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
    """Uniform random training batches from one dataset's frames, drawn from the caller's generator."""

    def __init__(self, dataset: EpisodeDataset, horizon: int) -> None:
        self.frames = ActionChunkFrames(dataset, horizon)
        if len(self.frames) == 0:
            raise ValueError("the stage's dataset has no frames")

    def __call__(self, rng: np.random.Generator, size: int) -> Batch:
        return self.frames.batch(rng.integers(0, len(self.frames), size=size))


def trainable_parameters(policy: FlowMatchingPolicy) -> list[nn.Parameter]:
    """The parameters pre-training left trainable (frozen encoders stay frozen)."""
    return [p for p in policy.parameters() if p.requires_grad]


POLICY_WEIGHTS = "policy.safetensors"
METHOD_TENSORS = "method.safetensors"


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

    def chunk_provider(self) -> ChunkProvider:
        return PolicyChunks(self.policy)

    def stage_settings(self, stage_index: int) -> TrainSettings:
        """The run's settings with a seed of its own per stage."""
        if stage_index < 1:
            raise ValueError(f"stages are numbered from 1, got {stage_index}")
        return replace(self.settings, seed=self.settings.seed * 1000 + stage_index)

    def sampler(self, dataset: EpisodeDataset) -> FrameSampler:
        return FrameSampler(dataset, self.policy.config.chunk_size)

    # resumable state ----------------------------------------------------------------------------
    def memory(self) -> dict[str, torch.Tensor]:
        """Tensors a method keeps beside the policy (masks, Fisher estimates); none by default."""
        return {}

    def restore_memory(self, tensors: dict[str, torch.Tensor], datasets: Sequence[EpisodeDataset]) -> None:
        if tensors:
            raise ValueError(f"{self.name} keeps no memory, got {sorted(tensors)[:3]}")

    def save_state(self, directory: Path) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        weights = {k: v.detach().cpu().contiguous() for k, v in self.policy.state_dict().items()}
        save_file(weights, str(directory / POLICY_WEIGHTS))
        memory = {k: v.detach().cpu().contiguous() for k, v in self.memory().items()}
        save_file(memory, str(directory / METHOD_TENSORS))

    def load_state(self, directory: Path, datasets: Sequence[EpisodeDataset]) -> None:
        self.policy.load_state_dict(load_file(str(directory / POLICY_WEIGHTS)))
        device = self.params[0].device
        memory = {k: v.to(device) for k, v in load_file(str(directory / METHOD_TENSORS)).items()}
        self.restore_memory(memory, datasets)


def stage_info(outcome: Any, **extra: Any) -> dict[str, Any]:
    """The JSON-ready facts of one stage trained by ``clare.finetune.train``."""
    return {**outcome.to_dict(), **extra}
