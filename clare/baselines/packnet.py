"""PackNet: each stage trains the still-free weights, keeps the largest ``keep_fraction`` of them,
retrains briefly and freezes them for good; the pruned rest is zeroed and free for later stages.

Evaluated as in the paper, without task ids: one network (the final mask state) serves every task,
so later stages' weights also act on earlier tasks. Tensors with two or more dimensions are pruned
per tensor; one-dimensional ones (biases, norms) learn in the first stage only, as PackNet does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import torch

from clare.baselines.base import PolicyMethod, stage_info
from clare.data.episodes import EpisodeDataset
from clare.finetune import TrainSettings, train
from clare.policy.modeling import FlowMatchingPolicy
from clare.progress import ProgressFn


class PackNet(PolicyMethod):
    name = "packnet"

    def __init__(
        self,
        policy: FlowMatchingPolicy,
        settings: TrainSettings,
        keep_fraction: float = 0.25,
        retrain_fraction: float = 0.2,
    ) -> None:
        super().__init__(policy, settings)
        if not 0 < keep_fraction <= 1 or not 0 <= retrain_fraction <= 1:
            raise ValueError(
                "need 0 < keep_fraction <= 1 and 0 <= retrain_fraction <= 1, "
                f"got {keep_fraction} and {retrain_fraction}"
            )
        self.keep_fraction = keep_fraction
        self.retrain_fraction = retrain_fraction
        # True where a weight is owned by an earlier stage and must never change again.
        self.frozen = [torch.zeros_like(p, dtype=torch.bool) for p in self.params]
        self._values: list[torch.Tensor] = []

    def free_fraction(self) -> float:
        total = sum(mask.numel() for mask in self.frozen)
        return sum(int((~mask).sum()) for mask in self.frozen) / total

    def _restore(self) -> None:
        """Put frozen entries back (AdamW's decay and momentum would otherwise move them)."""
        with torch.no_grad():
            for p, mask, value in zip(self.params, self.frozen, self._values, strict=True):
                p.copy_(torch.where(mask, value, p))

    def _snapshot(self) -> None:
        self._values = [p.detach().clone() for p in self.params]

    def prune(self) -> list[torch.Tensor]:
        """Per tensor, the top ``keep_fraction`` of free weights by magnitude; zero the other free ones.

        Returns the masks of the kept (newly owned) weights.
        """
        kept = []
        with torch.no_grad():
            for p, frozen in zip(self.params, self.frozen, strict=True):
                free = ~frozen
                if p.ndim < 2:
                    kept.append(free.clone())
                    continue
                count = int(free.sum())
                keep = int(round(self.keep_fraction * count))
                mask = torch.zeros_like(free)
                if keep > 0:
                    scores = torch.where(free, p.abs(), torch.full_like(p, -1.0)).flatten()
                    mask.view(-1)[scores.topk(keep).indices] = True
                p.masked_fill_(free & ~mask, 0.0)
                kept.append(mask)
        return kept

    def learn_stage(
        self, dataset: EpisodeDataset, stage_index: int, progress: ProgressFn | None = None
    ) -> dict[str, Any]:
        settings = self.stage_settings(stage_index)
        sample = self.sampler(dataset)
        self._snapshot()
        outcome = train(
            self.policy, sample, self.params, settings, progress, "packnet", after_step=self._restore
        )
        kept = self.prune()
        owned = self.frozen
        # Retraining moves only the kept weights: earlier stages' and the pruned zeros stay put.
        self.frozen = [~k for k in kept]
        self._snapshot()
        retrain = replace(
            settings, seed=settings.seed + 1, steps=max(1, round(self.retrain_fraction * settings.steps))
        )
        retrained = train(
            self.policy, sample, self.params, retrain, progress, "packnet retrain", after_step=self._restore
        )
        self.frozen = [f | k for f, k in zip(owned, kept, strict=True)]
        return stage_info(
            outcome,
            retrain_loss=retrained.loss,
            params_added=0,
            params_frozen_this_stage=sum(int(k.sum()) for k in kept),
            free_fraction=self.free_fraction(),
        )

    def memory(self) -> dict[str, torch.Tensor]:
        return {f"frozen.{i}": mask for i, mask in enumerate(self.frozen)}

    def restore_memory(self, tensors: dict[str, torch.Tensor], datasets: Sequence[EpisodeDataset]) -> None:
        if set(tensors) != {f"frozen.{i}" for i in range(len(self.params))}:
            raise ValueError("a PackNet state needs one frozen mask per trainable tensor")
        self.frozen = [tensors[f"frozen.{i}"].to(torch.bool) for i in range(len(self.params))]
