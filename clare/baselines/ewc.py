"""EWC: a diagonal Fisher from each stage's data anchors the weights that mattered to earlier stages."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from clare.baselines.base import FrameSampler, PolicyMethod, stage_info
from clare.data.episodes import EpisodeDataset
from clare.finetune import TrainSettings, train
from clare.policy.modeling import FlowMatchingPolicy
from clare.progress import ProgressFn


class ElasticWeightConsolidation(PolicyMethod):
    """Online EWC: Fisher estimates add up over stages (decayed by ``gamma``), the anchor is the
    latest stage's end point, and the penalty is ``lam / 2 * sum F (theta - anchor)^2``."""

    name = "ewc"

    def __init__(
        self,
        policy: FlowMatchingPolicy,
        settings: TrainSettings,
        lam: float = 1e4,
        gamma: float = 1.0,
        fisher_batches: int = 32,
    ) -> None:
        super().__init__(policy, settings)
        if lam < 0 or not 0 <= gamma <= 1 or fisher_batches < 1:
            raise ValueError(
                f"need lam >= 0, 0 <= gamma <= 1, fisher_batches >= 1; got {lam}, {gamma}, {fisher_batches}"
            )
        self.lam = lam
        self.gamma = gamma
        self.fisher_batches = fisher_batches
        self.fisher: list[torch.Tensor] | None = None
        self.anchor: list[torch.Tensor] | None = None

    def penalty(self) -> torch.Tensor:
        """Zero before the first stage is consolidated and at the anchor; quadratic away from it."""
        if self.fisher is None or self.anchor is None:
            return torch.zeros(())
        total = sum(
            (f * (p - a).pow(2)).sum() for p, f, a in zip(self.params, self.fisher, self.anchor, strict=True)
        )
        return 0.5 * self.lam * total

    def estimate_fisher(self, sample: FrameSampler, settings: TrainSettings) -> list[torch.Tensor]:
        """Mean squared gradient of the flow loss over ``fisher_batches`` batches (the empirical Fisher)."""
        fisher = [torch.zeros_like(p) for p in self.params]
        generator = torch.Generator(device="cpu").manual_seed(settings.seed + 7)
        rng = np.random.default_rng(settings.seed + 7)
        saved = [p.requires_grad for p in self.params]
        for p in self.params:
            p.requires_grad_(True)
        try:
            for _ in range(self.fisher_batches):
                batch = sample(rng, settings.batch_size)
                loss, _ = self.policy(batch, generator=generator)
                grads = torch.autograd.grad(loss, self.params, allow_unused=True)
                for f, g in zip(fisher, grads, strict=True):
                    if g is not None:
                        f.add_(g.detach().pow(2), alpha=1.0 / self.fisher_batches)
        finally:
            for p, flag in zip(self.params, saved, strict=True):
                p.requires_grad_(flag)
        return fisher

    def consolidate(self, sample: FrameSampler, settings: TrainSettings) -> None:
        new = self.estimate_fisher(sample, settings)
        if self.fisher is None:
            self.fisher = new
        else:
            self.fisher = [self.gamma * old + f for old, f in zip(self.fisher, new, strict=True)]
        self.anchor = [p.detach().clone() for p in self.params]

    def learn_stage(
        self, dataset: EpisodeDataset, stage_index: int, progress: ProgressFn | None = None
    ) -> dict[str, Any]:
        settings = self.stage_settings(stage_index)
        sample = self.sampler(dataset)
        outcome = train(self.policy, sample, self.params, settings, progress, "ewc", penalty=self.penalty)
        self.consolidate(sample, settings)
        return stage_info(outcome, params_added=0, params_trained=sum(p.numel() for p in self.params))

    def memory(self) -> dict[str, torch.Tensor]:
        if self.fisher is None or self.anchor is None:
            return {}
        return {
            **{f"fisher.{i}": f for i, f in enumerate(self.fisher)},
            **{f"anchor.{i}": a for i, a in enumerate(self.anchor)},
        }

    def restore_memory(self, tensors: dict[str, torch.Tensor], datasets: Sequence[EpisodeDataset]) -> None:
        if not tensors:
            self.fisher = self.anchor = None
            return
        count = len(self.params)
        if set(tensors) != {f"{kind}.{i}" for kind in ("fisher", "anchor") for i in range(count)}:
            raise ValueError("an EWC state needs a Fisher estimate and an anchor per trainable tensor")
        self.fisher = [tensors[f"fisher.{i}"] for i in range(count)]
        self.anchor = [tensors[f"anchor.{i}"] for i in range(count)]
