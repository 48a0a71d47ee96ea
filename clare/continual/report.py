"""What the router decided for one call: per layer and sample, the discriminator, adapter and errors."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from clare.continual.novelty import INSTRUCTION_DISTANCE, NOVELTY_THRESHOLD, NOVELTY_Z
from clare.continual.routing import NO_ADAPTER, LayerDecision, combined_z, novelty


@dataclass
class RoutingReport:
    """Decisions of every layer that ran in one routing session, shallow to deep; ``novelty_z`` and
    ``instruction_distance`` are the model's calibration of the novelty score (``ClareConfig``)."""

    layers: dict[str, LayerDecision]
    novelty_z: float = NOVELTY_Z
    instruction_distance: float | None = INSTRUCTION_DISTANCE
    threshold: float = NOVELTY_THRESHOLD

    @property
    def batch_size(self) -> int:
        return next(iter(self.layers.values())).adapter.shape[0] if self.layers else 0

    def adapters(self) -> dict[str, torch.Tensor]:
        """The adapter index per sample (B,) for each layer; NO_ADAPTER (-1) where none ran."""
        return {name: decision.adapter for name, decision in self.layers.items()}

    def novelty(self) -> torch.Tensor | None:
        """Per sample, in [0, 1]: high when no learned stage fits (``clare.continual.routing.novelty``)."""
        return novelty(list(self.layers.values()), self.novelty_z, self.instruction_distance)

    def combined_z(self) -> torch.Tensor | None:
        """Per sample, the z-score the novelty score squashes (``clare.continual.routing.combined_z``)."""
        return combined_z(list(self.layers.values()), self.novelty_z, self.instruction_distance)

    def sample(self, index: int) -> dict[str, Any]:
        """JSON-ready decision for sample ``index``."""
        if not 0 <= index < self.batch_size:
            raise IndexError(f"sample {index} is outside a batch of {self.batch_size}")
        return self._sample(index, self.novelty())

    def samples(self) -> list[dict[str, Any]]:
        """``sample(i)`` of every sample, the novelty computed once for the batch (a served batch)."""
        novelty = self.novelty()
        return [self._sample(index, novelty) for index in range(self.batch_size)]

    def _sample(self, index: int, novelty: torch.Tensor | None) -> dict[str, Any]:
        layers: dict[str, Any] = {}
        for name, decision in self.layers.items():
            adapter = int(decision.adapter[index])
            layers[name] = {
                "discriminator": None
                if decision.discriminator is None
                else int(decision.discriminator[index]),
                "adapter": None if adapter == NO_ADAPTER else adapter,
                "errors": [] if decision.errors is None else [float(e) for e in decision.errors[:, index]],
            }
        return {"layers": layers, "novelty": None if novelty is None else float(novelty[index])}
