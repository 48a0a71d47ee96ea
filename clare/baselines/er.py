"""Experience replay: half of every batch comes from stored demonstrations of earlier stages.

``episodes_per_stage`` bounds the buffer (the stored-data budget CLARE does without); None keeps
every demonstration of every earlier stage.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from clare.baselines.base import FrameSampler, PolicyMethod, merge_batches, stage_info
from clare.data.episodes import EpisodeDataset
from clare.finetune import Batch, TrainSettings, train
from clare.policy.datasets import concatenate
from clare.policy.modeling import FlowMatchingPolicy
from clare.progress import ProgressFn


class ReplayBuffer:
    """Stored episodes of the stages learned so far, up to ``episodes_per_stage`` from each.

    Which episodes a stage keeps depends on the seed and the stage alone, so a buffer rebuilt from
    the stages' datasets (a resumed run) holds what the original held.
    """

    def __init__(self, episodes_per_stage: int | None, seed: int) -> None:
        if episodes_per_stage is not None and episodes_per_stage < 1:
            raise ValueError(f"episodes_per_stage must be at least 1, got {episodes_per_stage}")
        self.episodes_per_stage = episodes_per_stage
        self.seed = seed
        self.stored: list[EpisodeDataset] = []

    def __len__(self) -> int:
        return sum(len(d.episodes) for d in self.stored)

    def add(self, dataset: EpisodeDataset) -> None:
        episodes = list(dataset.episodes)
        if self.episodes_per_stage is not None and len(episodes) > self.episodes_per_stage:
            rng = np.random.default_rng([self.seed, len(self.stored) + 1])
            keep = sorted(rng.choice(len(episodes), size=self.episodes_per_stage, replace=False))
            episodes = [episodes[i] for i in keep]
        self.stored.append(EpisodeDataset(dataset.schema, episodes, dataset.fps))

    def dataset(self) -> EpisodeDataset:
        return concatenate(self.stored)


class ExperienceReplay(PolicyMethod):
    """Fine-tunes the whole trainable policy on batches that are half new, half replayed data."""

    name = "er"

    def __init__(
        self, policy: FlowMatchingPolicy, settings: TrainSettings, episodes_per_stage: int | None = None
    ) -> None:
        super().__init__(policy, settings)
        if settings.batch_size < 2:
            raise ValueError("experience replay needs a batch size of at least 2 (half new, half old)")
        self.buffer = ReplayBuffer(episodes_per_stage, settings.seed)

    def learn_stage(
        self, dataset: EpisodeDataset, stage_index: int, progress: ProgressFn | None = None
    ) -> dict[str, Any]:
        current = self.sampler(dataset)
        if len(self.buffer):
            old = FrameSampler(self.buffer.dataset(), self.policy.config.chunk_size)

            def sample(rng: np.random.Generator, size: int) -> Batch:
                return merge_batches(current(rng, size - size // 2), old(rng, size // 2))
        else:
            sample = current
        outcome = train(
            self.policy, sample, self.params, self.stage_settings(stage_index), progress, "replay"
        )
        self.buffer.add(dataset)
        return stage_info(
            outcome,
            params_added=0,
            params_trained=sum(p.numel() for p in self.params),
            replay_episodes=len(self.buffer),
        )

    def restore_memory(self, tensors: dict[str, torch.Tensor], datasets: Sequence[EpisodeDataset]) -> None:
        """The buffer is rebuilt from the datasets of the stages done: what ``learn_stage`` stored."""
        super().restore_memory(tensors, datasets)
        self.buffer.stored = []
        for dataset in datasets:
            self.buffer.add(dataset)
