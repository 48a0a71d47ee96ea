"""Discriminators (paper Eq. 4-6): autoencoders on a layer's input whose reconstruction error says
how familiar the input is, with running statistics that make errors of different autoencoders comparable."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

STD_FLOOR = 1e-6


def per_sample_error(x: torch.Tensor, reconstruction: torch.Tensor) -> torch.Tensor:
    """``||x - D(x)||_2`` per feature vector of x (B, ..., D), averaged over any token axes."""
    error = (reconstruction - x).norm(dim=-1)
    return error.flatten(1).mean(-1) if error.dim() > 1 else error


class Discriminator(nn.Module):
    """A D-h1-...-hk-D ReLU autoencoder with an EMA of its error's mean and standard deviation."""

    def __init__(self, in_features: int, hidden: Sequence[int]) -> None:
        super().__init__()
        sizes = [in_features, *hidden, in_features]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True))
        self.register_buffer("error_mean", torch.zeros(()))
        self.register_buffer("error_std", torch.ones(()))
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))

    def reconstruct(self, x: torch.Tensor) -> torch.Tensor:
        for index, linear in enumerate(self.linears):
            x = linear(x)
            if index < len(self.linears) - 1:
                x = torch.relu(x)
        return x

    def error(self, x: torch.Tensor) -> torch.Tensor:
        """Reconstruction error per sample (Eq. 4); its mean is the training loss (Eq. 5)."""
        return per_sample_error(x, self.reconstruct(x))

    @torch.no_grad()
    def update_statistics(self, errors: torch.Tensor, momentum: float) -> None:
        """EMA of the batch mean and standard deviation; the first batch sets them outright."""
        errors = errors.detach().float()
        batch_mean = errors.mean()
        batch_std = errors.std(unbiased=False) if errors.numel() > 1 else torch.zeros_like(batch_mean)
        if int(self.num_updates) == 0:
            self.error_mean.copy_(batch_mean)
            self.error_std.copy_(batch_std)
        else:
            variance = (1 - momentum) * self.error_std**2 + momentum * batch_std**2
            self.error_mean.mul_(1 - momentum).add_(momentum * batch_mean)
            self.error_std.copy_(variance.sqrt())
        self.num_updates.add_(1)


@dataclass
class StackedDiscriminators:
    """All discriminators of one layer in stacked tensors, so one batched matmul chain scores them all.

    The stacks are the storage: ``adopt`` re-points every discriminator's parameters and statistics
    to views of them, so nothing is held twice and in-place updates (training, loading, statistics)
    show in both at once.
    """

    weights: list[torch.Tensor]  # (J, in, out) per linear
    biases: list[torch.Tensor]  # (J, 1, out) per linear
    error_mean: torch.Tensor  # (J,)
    error_std: torch.Tensor  # (J,)

    @classmethod
    @torch.no_grad()
    def adopt(cls, discriminators: Sequence[Discriminator]) -> StackedDiscriminators:
        depth = len(discriminators[0].linears)
        weights = [torch.stack([d.linears[i].weight.t() for d in discriminators]) for i in range(depth)]
        biases = [torch.stack([d.linears[i].bias for d in discriminators])[:, None] for i in range(depth)]
        mean = torch.stack([d.error_mean for d in discriminators])
        std = torch.stack([d.error_std for d in discriminators])
        for j, d in enumerate(discriminators):
            for i, linear in enumerate(d.linears):
                linear.weight.data = weights[i][j].t()
                linear.bias.data = biases[i][j, 0]
            d.error_mean = mean[j]
            d.error_std = std[j]
        return cls(weights, biases, mean, std)

    def errors(self, x: torch.Tensor) -> torch.Tensor:
        """Errors (J, B) of every discriminator on x (B, ..., D)."""
        flat = x.reshape(-1, x.shape[-1])
        last = len(self.weights) - 1
        h = flat.expand(self.error_mean.shape[0], *flat.shape)  # (J, N, D), a view: no copy
        for index, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(bias, h, weight)
            if index < last:
                h = h.relu_()
        error = torch.linalg.vector_norm(h.sub_(flat), dim=-1)  # (J, N)
        return error.view(error.shape[0], x.shape[0], -1).mean(-1)

    def z_scores(self, errors: torch.Tensor) -> torch.Tensor:
        """Per-sample ``(e - mu) / sigma`` (J, B); Eq. 6 is its mean over the data."""
        return (errors - self.error_mean[:, None]) / self.error_std.clamp_min(STD_FLOOR)[:, None]
