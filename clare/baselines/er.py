"""Experience replay: half of every batch comes from stored demonstrations of earlier stages."""

from __future__ import annotations

from typing import Any

import numpy as np

from clare.baselines.base import (
    Batch,
    FrameSampler,
    PolicyMethod,
    ProgressFn,
    TrainSettings,
    merge_batches,
    train,
)
from clare.data.episodes import EpisodeDataset
from clare.policy.datasets import concatenate
from clare.policy.modeling import FlowMatchingPolicy


class ReplayBuffer:
    """Stored episodes of the stages learned so far, up to ``episodes_per_stage`` from each."""

    def __init__(self, episodes_per_stage: int | None, seed: int) -> None:
        if episodes_per_stage is not None and episodes_per_stage < 1:
            raise ValueError(f"episodes_per_stage must be at least 1, got {episodes_per_stage}")
        self.episodes_per_stage = episodes_per_stage
        self.rng = np.random.default_rng(seed)
        self.stored: list[EpisodeDataset] = []

    def __len__(self) -> int:
        return sum(len(d.episodes) for d in self.stored)

    def add(self, dataset: EpisodeDataset) -> None:
        episodes = list(dataset.episodes)
        if self.episodes_per_stage is not None and len(episodes) > self.episodes_per_stage:
            keep = sorted(self.rng.choice(len(episodes), size=self.episodes_per_stage, replace=False))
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
        settings = self.stage_settings(stage_index)
        current = self.sampler(dataset, stage_index)
        if len(self.buffer):
            old = FrameSampler(self.buffer.dataset(), self.policy.config.chunk_size, settings.seed + 1)

            def sample(size: int) -> Batch:
                return merge_batches(current(size - size // 2), old(size // 2))
        else:
            sample = current
        info = train(self.policy, sample, self.params, settings, progress, "replay")
        self.buffer.add(dataset)
        return {
            **info,
            "params_added": 0,
            "params_trained": sum(p.numel() for p in self.params),
            "replay_episodes": len(self.buffer),
        }
