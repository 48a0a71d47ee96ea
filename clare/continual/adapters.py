"""Adapters (paper Eq. 2-3): side branches whose output is added to a frozen module's output."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from clare.continual.config import ClareConfig


class MLPAdapter(nn.Module):
    """``W_up ReLU(W_down x)``; ``W_up`` starts at zero so a new adapter leaves the model unchanged."""

    def __init__(self, in_features: int, out_features: int, width: int) -> None:
        super().__init__()
        self.down = nn.Linear(in_features, width)
        self.up = nn.Linear(width, out_features)
        nn.init.zeros_(self.up.weight)
        nn.init.zeros_(self.up.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # functional calls skip two submodule dispatches on the inference path
        down, up = self.down, self.up
        return F.linear(torch.relu(F.linear(x, down.weight, down.bias)), up.weight, up.bias)


class LoRAAdapter(nn.Module):
    """Low-rank ``(alpha / r) B A x`` (paper Sec. V-C); ``B`` starts at zero like LoRA's."""

    def __init__(self, in_features: int, out_features: int, rank: int, alpha: float) -> None:
        super().__init__()
        self.lora_a = nn.Parameter(torch.empty(rank, in_features))
        self.lora_b = nn.Parameter(torch.zeros(out_features, rank))
        nn.init.kaiming_uniform_(self.lora_a, a=math.sqrt(5))
        self.scale = alpha / rank

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x @ self.lora_a.t()) @ self.lora_b.t() * self.scale


def make_adapter(layer: str, in_features: int, out_features: int, config: ClareConfig) -> nn.Module:
    """The adapter type the configuration names, sized for expandable layer ``layer``, frozen: only a
    stage's own training ever unfreezes its new adapters, and only while it trains them."""
    width = config.width_for(layer)
    if config.adapter == "lora":
        adapter: nn.Module = LoRAAdapter(in_features, out_features, width, config.lora_alpha)
    else:
        adapter = MLPAdapter(in_features, out_features, width)
    return adapter.requires_grad_(False)
