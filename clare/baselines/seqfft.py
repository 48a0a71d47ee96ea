"""SeqFFT: full fine-tuning of everything pre-training left trainable, one stage after another."""

from __future__ import annotations

from typing import Any

from clare.baselines.base import PolicyMethod, ProgressFn, train
from clare.data.episodes import EpisodeDataset


class SeqFFT(PolicyMethod):
    """The lower bound on memory: nothing protects earlier tasks from the new stage's gradients."""

    name = "seqfft"

    def learn_stage(
        self, dataset: EpisodeDataset, stage_index: int, progress: ProgressFn | None = None
    ) -> dict[str, Any]:
        info = train(
            self.policy,
            self.sampler(dataset, stage_index),
            self.params,
            self.stage_settings(stage_index),
            progress,
            "finetune",
        )
        return {**info, "params_added": 0, "params_trained": sum(p.numel() for p in self.params)}
