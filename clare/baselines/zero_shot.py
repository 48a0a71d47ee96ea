"""Zero-shot: the pre-trained base, never changed; every stage learns nothing.

Its success matrix is the base's own success on each task, what forward transfer is read against.
Under paired evaluation the same model replays the same episodes, so the runner evaluates it once, at
stage 0, and every later cell is that evaluation (``evaluates = "once"``).
"""

from __future__ import annotations

from typing import Any

from clare.baselines.base import PolicyMethod
from clare.data.episodes import EpisodeDataset
from clare.progress import ProgressFn


class ZeroShot(PolicyMethod):
    name = "zero_shot"
    evaluates = "once"

    def learn_stage(
        self, dataset: EpisodeDataset, stage_index: int, progress: ProgressFn | None = None
    ) -> dict[str, Any]:
        if stage_index < 1:
            raise ValueError(f"stages are numbered from 1, got {stage_index}")
        return {"loss": None, "params_added": 0, "params_trained": 0}
