"""The per-task reference: each stage fine-tunes the pre-trained base afresh on that task alone.

It is no continual learner (stage n's model knows only task n), so it is evaluated on the current
task only: r[n][n] is what whole-network fine-tuning from the base reaches on task n with the same
steps, the yardstick for CLARE's forward transfer beside SeqFFT's. It is a reference, not a ceiling:
a method that shares what earlier tasks taught can score above it.
"""

from __future__ import annotations

from typing import Any

from clare.baselines.seqfft import SeqFFT
from clare.data.episodes import EpisodeDataset
from clare.finetune import TrainSettings
from clare.policy.modeling import FlowMatchingPolicy
from clare.progress import ProgressFn


class PerTaskReference(SeqFFT):
    """SeqFFT's stage, started each time from the base."""

    name = "per_task_ref"
    label = "finetune from base"
    evaluates = "current"  # the runner evaluates only the stage's own task

    def __init__(self, policy: FlowMatchingPolicy, settings: TrainSettings) -> None:
        super().__init__(policy, settings)
        self.base_state = {k: v.detach().clone() for k, v in policy.state_dict().items()}

    def learn_stage(
        self, dataset: EpisodeDataset, stage_index: int, progress: ProgressFn | None = None
    ) -> dict[str, Any]:
        self.policy.load_state_dict(self.base_state)
        return super().learn_stage(dataset, stage_index, progress)
