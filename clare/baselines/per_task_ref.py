"""The per-task reference: each stage fine-tunes the pre-trained base afresh on that task alone.

It is no continual learner (stage n's model knows only task n), so it is evaluated on the current
task only: r[n][n] is what whole-network fine-tuning from the base reaches on task n with the same
steps, the yardstick for CLARE's forward transfer beside SeqFFT's. It is a reference, not a ceiling:
a method that shares what earlier tasks taught can score above it.
"""

from __future__ import annotations

from typing import Any

from clare.baselines.base import PolicyMethod, stage_info
from clare.data.episodes import EpisodeDataset
from clare.finetune import TrainSettings, train
from clare.policy.modeling import FlowMatchingPolicy
from clare.progress import ProgressFn


class PerTaskReference(PolicyMethod):
    name = "per_task_ref"
    evaluates = "current"  # the runner evaluates only the stage's own task

    def __init__(self, policy: FlowMatchingPolicy, settings: TrainSettings) -> None:
        super().__init__(policy, settings)
        self.base_state = {k: v.detach().clone() for k, v in policy.state_dict().items()}

    def learn_stage(
        self, dataset: EpisodeDataset, stage_index: int, progress: ProgressFn | None = None
    ) -> dict[str, Any]:
        self.policy.load_state_dict(self.base_state)
        outcome = train(
            self.policy,
            self.sampler(dataset),
            self.params,
            self.stage_settings(stage_index),
            progress,
            "finetune from base",
        )
        return stage_info(outcome, params_added=0, params_trained=sum(p.numel() for p in self.params))
