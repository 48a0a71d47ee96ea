"""Discriminators (paper Eq. 4-6): autoencoders on a layer's input whose reconstruction error says
how familiar the input is, with running statistics that make errors of different autoencoders comparable."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

STD_FLOOR = 1e-6
# An error whose standard deviation is below this fraction of its mean comes from an input that did
# not vary (the text projection of a one-instruction stage): such a layer tells stages apart but says
# nothing about how familiar a frame is.
NEAR_CONSTANT_CV = 1e-3


def near_constant(mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Whether errors with this mean and standard deviation came from a (nearly) constant input."""
    return std < NEAR_CONSTANT_CV * mean.abs().clamp_min(STD_FLOOR)


def per_sample_error(x: torch.Tensor, reconstruction: torch.Tensor) -> torch.Tensor:
    """``||x - D(x)||_2`` per feature vector of x (B, ..., D), averaged over any token axes."""
    error = (reconstruction - x).norm(dim=-1)
    return error.flatten(1).mean(-1) if error.dim() > 1 else error


def effective_std(mean: torch.Tensor, std: torch.Tensor, ratio: float) -> torch.Tensor:
    """The spread a z-score divides by: the error's standard deviation, but at least ``ratio`` times
    its mean (and STD_FLOOR). A layer whose input barely varies within a stage (the text projection
    sees one instruction per task) has an error std near zero; without the floor any small change
    of its input, a reworded instruction, would score z of 1e3-1e6."""
    return torch.maximum(std, mean * ratio).clamp_min(STD_FLOOR)


def activated(hidden: Sequence[int], bottleneck: str) -> list[bool]:
    """Per linear of a D-h1-...-hk-D autoencoder, whether a ReLU follows it: every hidden layer's, but
    the bottleneck (the narrowest hidden layer) stays linear unless ``bottleneck="relu"``. A ReLU on a
    code of a few units can switch one off for every input, and the autoencoder then never learns to
    reconstruct (the reference implementation's bottleneck has no activation either)."""
    narrowest = min(range(len(hidden)), key=lambda i: hidden[i]) if hidden else -1
    return [i < len(hidden) and (bottleneck == "relu" or i != narrowest) for i in range(len(hidden) + 1)]


class Discriminator(nn.Module):
    """A D-h1-...-hk-D autoencoder (ReLU between layers, see ``activated``) with the mean and standard
    deviation of its error on its stage, and the mean of the inputs it learned (``input_mean``).

    ``input_mean`` is where a layer whose input never varies within a stage (the text projection: one
    instruction per task) sits for this stage: how far an input lies from it is the exact distance to
    the stage's instruction, which the reconstruction error only approximates. ``input_count`` is how
    many inputs it averages: 0 for a discriminator whose stage was saved before it was recorded.

    It is created frozen; only its own stage's training unfreezes it, and only while it trains.
    """

    def __init__(self, in_features: int, hidden: Sequence[int], bottleneck: str = "linear") -> None:
        super().__init__()
        sizes = [in_features, *hidden, in_features]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True))
        self.relu = activated(hidden, bottleneck)
        self.register_buffer("error_mean", torch.zeros(()))
        self.register_buffer("error_std", torch.ones(()))
        # how many errors the statistics describe (named for the running average it once counted)
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("input_mean", torch.zeros(in_features))
        self.register_buffer("input_count", torch.zeros((), dtype=torch.long))
        self.requires_grad_(False)

    @property
    def has_input_mean(self) -> bool:
        return bool(self.input_count > 0)

    def reconstruct(self, x: torch.Tensor) -> torch.Tensor:
        for linear, relu in zip(self.linears, self.relu, strict=True):
            x = linear(x)
            if relu:
                x = torch.relu(x)
        return x

    def error(self, x: torch.Tensor) -> torch.Tensor:
        """Reconstruction error per sample (Eq. 4); its mean is the training loss (Eq. 5)."""
        return per_sample_error(x, self.reconstruct(x))

    @torch.no_grad()
    def set_statistics(self, errors: torch.Tensor, inputs: torch.Tensor) -> None:
        """Mean and (population) standard deviation of exactly ``errors``: the errors of the final
        weights on every feature of the stage, so no batch boundary biases them; and the mean of
        those features ``inputs`` (N, ..., D)."""
        errors = errors.detach().double().flatten()
        if errors.numel() == 0:
            raise ValueError("statistics need at least one error")
        if inputs.shape[-1] != self.input_mean.shape[0]:
            width = self.input_mean.shape[0]
            raise ValueError(f"inputs of width {inputs.shape[-1]}, the discriminator reads {width}")
        flat = inputs.detach().reshape(-1, inputs.shape[-1])
        self.input_mean.copy_(flat.double().mean(0))
        self.input_count.fill_(flat.shape[0])
        self.error_mean.copy_(errors.mean())
        self.error_std.copy_(errors.std(unbiased=False) if errors.numel() > 1 else torch.zeros(()))
        self.num_updates.fill_(errors.numel())
