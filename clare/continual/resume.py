"""Resumable adapter training (phase 1 of a stage, the long one): what is saved now and then so that a
restarted worker continues where a lost one stopped. A restored state continues bit for bit: the
adapters, the optimizer and schedule, and both random streams (batches and flow-matching noise)."""

from __future__ import annotations

import copy
from typing import Any, Protocol

import numpy as np
import torch

from clare.continual.config import ClareConfig
from clare.continual.policy import ClarePolicy

STATE_FORMAT = 1
# Settings that shape the training trajectory; a state saved under others is not resumed.
TRAJECTORY_FIELDS = ("adapter_steps", "adapter_batch", "adapter_lr", "seed")


class TrainingCheckpoint(Protocol):
    """Where run_stage keeps its phase-1 state; ``load`` gives the last saved one, or None."""

    def due(self, step: int) -> bool: ...

    def save(self, state: dict[str, Any]) -> None: ...

    def load(self) -> dict[str, Any] | None: ...


def _adapter_tensors(model: ClarePolicy, stage: int) -> dict[str, torch.Tensor]:
    return {
        f"{layer.name}/{k}/{name}": tensor
        for layer in model.expandable()
        for k in layer.adapters_of_stage(stage)
        for name, tensor in layer.adapters[k].state_dict(keep_vars=True).items()
    }


def training_state(
    model: ClarePolicy,
    stage: int,
    step: int,
    config: ClareConfig,
    optimizer: torch.optim.Optimizer,
    schedule: torch.optim.lr_scheduler.LRScheduler,
    rng: np.random.Generator,
    losses: list[float],
) -> dict[str, Any]:
    """Everything needed to continue after ``step`` (call inside the training loop's forked RNG)."""
    return {
        "format": STATE_FORMAT,
        "stage": stage,
        "step": step,
        "config": {name: getattr(config, name) for name in TRAJECTORY_FIELDS},
        "adapters": {k: v.detach().cpu().clone() for k, v in _adapter_tensors(model, stage).items()},
        "optimizer": copy.deepcopy(optimizer.state_dict()),  # its tensors are the live moments
        "schedule": copy.deepcopy(schedule.state_dict()),
        "numpy_rng": rng.bit_generator.state,
        "torch_rng": torch.get_rng_state(),
        "losses": list(losses),
    }


def restore_training_state(
    state: dict[str, Any],
    model: ClarePolicy,
    stage: int,
    config: ClareConfig,
    optimizer: torch.optim.Optimizer,
    schedule: torch.optim.lr_scheduler.LRScheduler,
    rng: np.random.Generator,
) -> tuple[int, list[float]] | None:
    """Load ``state`` into the stage's training; (next step, losses so far), or None if it does not fit."""
    tensors = _adapter_tensors(model, stage)
    fits = (
        state.get("format") == STATE_FORMAT
        and state.get("stage") == stage
        and state.get("config") == {name: getattr(config, name) for name in TRAJECTORY_FIELDS}
        and set(state.get("adapters", {})) == set(tensors)
        and all(state["adapters"][k].shape == v.shape for k, v in tensors.items())
        and 0 < int(state.get("step", 0)) < config.adapter_steps
    )
    if not fits:
        return None
    with torch.no_grad():
        for key, tensor in tensors.items():
            tensor.copy_(state["adapters"][key])
    optimizer.load_state_dict(state["optimizer"])
    schedule.load_state_dict(state["schedule"])
    rng.bit_generator.state = state["numpy_rng"]
    torch.set_rng_state(state["torch_rng"])
    return int(state["step"]) + 1, list(state["losses"])
