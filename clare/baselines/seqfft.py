"""SeqFFT: full fine-tuning of everything pre-training left trainable, one stage after another."""

from __future__ import annotations

from typing import Any

from clare.baselines.base import PolicyMethod, stage_info
from clare.data.episodes import EpisodeDataset
from clare.finetune import train
from clare.progress import ProgressFn


class SeqFFT(PolicyMethod):
    """The lower bound on memory: nothing protects earlier tasks from the new stage's gradients."""

    name = "seqfft"
    label = "finetune"  # the progress lines' phase

    def learn_stage(
        self, dataset: EpisodeDataset, stage_index: int, progress: ProgressFn | None = None
    ) -> dict[str, Any]:
        outcome = train(
            self.policy,
            self.sampler(dataset),
            self.params,
            self.stage_settings(stage_index),
            progress,
            self.label,
        )
        return stage_info(outcome, params_added=0, params_trained=sum(p.numel() for p in self.params))
