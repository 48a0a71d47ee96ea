"""Mean/std normalisation of state and action, computed from a dataset and stored with the checkpoint."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from clare.data.episodes import EpisodeDataset

# A dimension that varies less than this in the data is left unscaled: pre-training data often holds
# dimensions that never move (Meta-World's second-object slots), and dividing them by a tiny std would
# blow up every later task that does move them by orders of magnitude.
CONSTANT_STD = 1e-3
# A varying state dimension is scaled by at most 1 / STATE_STD_FLOOR: a unit step of any raw state value
# moves its normalised value by at most 10, so one narrow dimension of the pre-training data (a
# position that moved a few centimetres) cannot dominate a later task's input (issue 25). Actions keep
# their own spread: they are the flow's target, not an input.
STATE_STD_FLOOR = 0.1


@dataclass
class NormalizationStats:
    """Per-dimension mean and std of the state and the action (float32 vectors)."""

    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray

    @classmethod
    def from_dataset(cls, dataset: EpisodeDataset | list[EpisodeDataset]) -> NormalizationStats:
        datasets = dataset if isinstance(dataset, list) else [dataset]
        episodes = [e for d in datasets for e in d.episodes]
        if not episodes:
            raise ValueError("cannot compute normalisation statistics of a dataset with no episodes")
        state = np.concatenate([e.state for e in episodes]).astype(np.float64)
        action = np.concatenate([e.action for e in episodes]).astype(np.float64)
        return cls(
            state_mean=state.mean(0).astype(np.float32),
            state_std=floored_state_std(_unscaled_if_constant(state.std(0))),
            action_mean=action.mean(0).astype(np.float32),
            action_std=_unscaled_if_constant(action.std(0)),
        )

    @classmethod
    def identity(cls, state_dim: int, action_dim: int) -> NormalizationStats:
        return cls(
            state_mean=np.zeros(state_dim, np.float32),
            state_std=np.ones(state_dim, np.float32),
            action_mean=np.zeros(action_dim, np.float32),
            action_std=np.ones(action_dim, np.float32),
        )

    def to_dict(self) -> dict[str, list[float]]:
        return {name: [float(v) for v in getattr(self, name)] for name in self._names()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NormalizationStats:
        """Statistics as ``to_dict`` stored them. A constant dimension of a checkpoint written before
        constants were left unscaled (its std stored as 0) is unscaled here too: on the data it was
        computed from it is its mean, so nothing the checkpoint learned changes, and a later task that
        moves it is no longer multiplied by 1/std_floor."""
        missing = [name for name in cls._names() if name not in data]
        if missing:
            raise ValueError(f"normalisation statistics are missing {missing}")
        values = {name: np.asarray(data[name], dtype=np.float32) for name in cls._names()}
        for name in ("state_std", "action_std"):
            values[name] = _unscaled_if_constant(values[name])
        return cls(**values)

    @staticmethod
    def _names() -> tuple[str, ...]:
        return ("state_mean", "state_std", "action_mean", "action_std")


def _unscaled_if_constant(std: np.ndarray) -> np.ndarray:
    return np.where(std < CONSTANT_STD, 1.0, std).astype(np.float32)


def floored_state_std(std: np.ndarray) -> np.ndarray:
    """A state std with its varying dimensions floored at STATE_STD_FLOOR (constant ones are 1.0)."""
    return np.maximum(std, STATE_STD_FLOOR).astype(np.float32)


class Normalizer(nn.Module):
    """Applies NormalizationStats as tensors; a floor on std keeps constant dimensions finite."""

    def __init__(self, stats: NormalizationStats, std_floor: float) -> None:
        super().__init__()
        self.stats = stats
        for name in NormalizationStats._names():
            value = torch.as_tensor(getattr(stats, name), dtype=torch.float32)
            if name.endswith("_std"):
                value = value.clamp_min(std_floor)
            self.register_buffer(name, value, persistent=False)

    def state(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.state_mean) / self.state_std

    def action(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.action_mean) / self.action_std

    def unaction(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.action_std + self.action_mean
