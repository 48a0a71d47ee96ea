"""SeqLoRA: a fresh low-rank adapter on every linear layer each stage, merged into the weights after it.

Every ``nn.Linear`` of the policy outside a frozen vision backbone gets one (the projections,
attention, feed-forward, AdaLN modulation, time embedding and action heads), so the merged model has
exactly the base's shape: SeqLoRA adds no parameters, and it forgets like sequential fine-tuning
of a low-rank subspace.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from clare.baselines.base import PolicyMethod, stage_info
from clare.data.episodes import EpisodeDataset
from clare.finetune import TrainSettings, train
from clare.policy.modeling import FlowMatchingPolicy
from clare.progress import ProgressFn


class LoRABranch(nn.Module):
    """``scale * up(down(x))`` beside a frozen linear; ``up`` starts at zero, so it adds nothing at first."""

    def __init__(self, layer: nn.Linear, rank: int, alpha: float) -> None:
        super().__init__()
        weight = layer.weight
        self.down = nn.Linear(layer.in_features, rank, bias=False).to(weight.device, weight.dtype)
        self.up = nn.Linear(rank, layer.out_features, bias=False).to(weight.device, weight.dtype)
        nn.init.kaiming_uniform_(self.down.weight, a=math.sqrt(5))
        nn.init.zeros_(self.up.weight)
        self.scale = alpha / rank

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.up(self.down(x)) * self.scale

    def delta_weight(self) -> torch.Tensor:
        return self.scale * (self.up.weight @ self.down.weight)


def lora_targets(policy: FlowMatchingPolicy) -> dict[str, nn.Linear]:
    """Every linear layer of the policy except those inside the vision encoder."""
    return {
        name: module
        for name, module in policy.named_modules()
        if isinstance(module, nn.Linear) and not name.startswith("vision_encoder.")
    }


class LoRAAdapters:
    """One stage's branches, attached by forward hooks; ``merge`` folds them in and detaches them."""

    def __init__(self, policy: FlowMatchingPolicy, rank: int, alpha: float) -> None:
        self.layers = lora_targets(policy)
        self.branches = nn.ModuleDict(
            {name.replace(".", "__"): LoRABranch(layer, rank, alpha) for name, layer in self.layers.items()}
        )
        self._hooks = [
            layer.register_forward_hook(self._hook(self.branches[name.replace(".", "__")]))
            for name, layer in self.layers.items()
        ]

    @staticmethod
    def _hook(branch: LoRABranch) -> Any:
        def add(module: nn.Module, args: tuple, output: torch.Tensor) -> torch.Tensor:
            return output + branch(args[0])

        return add

    def parameters(self) -> list[nn.Parameter]:
        return list(self.branches.parameters())

    def detach(self) -> None:
        for hook in self._hooks:
            hook.remove()
        self._hooks = []

    @torch.no_grad()
    def merge(self) -> None:
        """W <- W + scale * up @ down for every layer, then the branches are gone."""
        self.detach()
        for name, layer in self.layers.items():
            layer.weight.add_(self.branches[name.replace(".", "__")].delta_weight())


class SeqLoRA(PolicyMethod):
    name = "seqlora"

    def __init__(
        self, policy: FlowMatchingPolicy, settings: TrainSettings, rank: int = 16, alpha: float = 16.0
    ) -> None:
        super().__init__(policy, settings)
        if rank < 1 or not alpha > 0:
            raise ValueError(f"LoRA needs rank >= 1 and alpha > 0, got rank={rank}, alpha={alpha}")
        self.rank = rank
        self.alpha = alpha

    def learn_stage(
        self, dataset: EpisodeDataset, stage_index: int, progress: ProgressFn | None = None
    ) -> dict[str, Any]:
        settings = self.stage_settings(stage_index)
        adapters = LoRAAdapters(self.policy, self.rank, self.alpha)
        try:
            outcome = train(
                self.policy, self.sampler(dataset), adapters.parameters(), settings, progress, "lora"
            )
        except BaseException:
            adapters.detach()
            raise
        adapters.merge()
        return stage_info(
            outcome,
            params_added=0,
            params_trained=sum(p.numel() for p in adapters.parameters()),
            lora_layers=len(adapters.layers),
        )
