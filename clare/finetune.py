"""The one optimisation loop of every continual-learning method: CLARE's adapter phase and every baseline.

AdamW with cosine decay on the flow-matching loss (plus an optional penalty) over the given
parameters only, gradients clipped by norm. Batches are drawn by the caller's sampler from the
loop's own numpy generator and the flow noise from the loop's own torch generator, on the CPU, so a
run is one deterministic function of its settings on any device, and a saved state (``state`` /
``restore``: parameters, moments, schedule and both generators) continues bit for bit.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from clare.progress import ProgressFn

Batch = dict[str, Any]
Sampler = Callable[[np.random.Generator, int], Batch]  # (rng, batch size) -> training batch
LOSS_WINDOW = 20  # a phase's loss is the mean of its last LOSS_WINDOW steps
CURVE_EVERY = 50  # a phase's loss curve holds the mean loss of every CURVE_EVERY steps
STATE_FORMAT = 2


@dataclass(frozen=True)
class TrainSettings:
    """Optimisation of one phase; the same fields for CLARE and every baseline so they compare fairly."""

    steps: int = 300
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.steps <= 0 or self.batch_size <= 0:
            raise ValueError(f"steps ({self.steps}) and batch_size ({self.batch_size}) must be positive")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if self.grad_clip < 0 or self.weight_decay < 0:
            raise ValueError("grad_clip and weight_decay must be >= 0")


class TrainingCheckpoint(Protocol):
    """Where a long phase keeps its state; ``load`` gives the last saved one, or None."""

    def due(self, step: int) -> bool: ...

    def save(self, state: dict[str, Any]) -> None: ...

    def load(self) -> dict[str, Any] | None: ...


@dataclass
class TrainOutcome:
    loss: float  # mean flow loss of the last LOSS_WINDOW steps
    train_seconds: float
    samples_per_second: float  # of the steps this call ran (a resumed phase counts only its own)
    penalty: float | None = None
    resumed_after_step: int | None = None
    losses: list[float] | None = None

    def curve(self) -> list[float]:
        """The mean loss of each CURVE_EVERY steps (the last window may be shorter)."""
        losses = self.losses or []
        return [float(np.mean(losses[i : i + CURVE_EVERY])) for i in range(0, len(losses), CURVE_EVERY)]

    def to_dict(self) -> dict[str, Any]:
        data = {k: v for k, v in asdict(self).items() if v is not None and k != "losses"}
        if self.losses:
            data["loss_curve"] = self.curve()
            data["loss_curve_every"] = CURVE_EVERY
        return data


class _Loop:
    """One phase's optimiser, schedule and generators, and what it has done so far."""

    def __init__(self, params: list[nn.Parameter], settings: TrainSettings) -> None:
        self.params = params
        self.settings = settings
        # foreach: one fused update over all tensors (about 10% of a SeqFFT step on the CPU, measured)
        self.optimizer = torch.optim.AdamW(
            params, lr=settings.lr, weight_decay=settings.weight_decay, foreach=True
        )
        self.schedule = torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=settings.steps)
        self.rng = np.random.default_rng(settings.seed)
        self.generator = torch.Generator(device="cpu").manual_seed(settings.seed)
        self.losses: list[float] = []
        self.penalties: list[float] = []
        self.step = 0

    def fingerprint(self) -> dict[str, Any]:
        return {**asdict(self.settings), "shapes": [list(p.shape) for p in self.params]}

    def state(self) -> dict[str, Any]:
        return {
            "format": STATE_FORMAT,
            "step": self.step,
            "fingerprint": self.fingerprint(),
            "params": [p.detach().cpu().clone() for p in self.params],
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "schedule": copy.deepcopy(self.schedule.state_dict()),
            "numpy_rng": self.rng.bit_generator.state,
            "torch_generator": self.generator.get_state(),
            "losses": list(self.losses),
            "penalties": list(self.penalties),
        }

    def restore(self, state: dict[str, Any]) -> bool:
        """Continue from ``state`` if it was saved by this phase under these settings."""
        fits = (
            state.get("format") == STATE_FORMAT
            and state.get("fingerprint") == self.fingerprint()
            and 0 < int(state.get("step", 0)) < self.settings.steps
        )
        if not fits:
            return False
        with torch.no_grad():
            for param, saved in zip(self.params, state["params"], strict=True):
                param.copy_(saved)
        self.optimizer.load_state_dict(state["optimizer"])
        self.schedule.load_state_dict(state["schedule"])
        self.rng.bit_generator.state = state["numpy_rng"]
        self.generator.set_state(state["torch_generator"])
        self.losses = list(state["losses"])
        self.penalties = list(state["penalties"])
        self.step = int(state["step"])
        return True


def train(
    module: nn.Module,
    sample: Sampler,
    params: Sequence[nn.Parameter],
    settings: TrainSettings,
    progress: ProgressFn | None = None,
    phase: str = "train",
    penalty: Callable[[], torch.Tensor] | None = None,
    after_step: Callable[[], None] | None = None,
    checkpoint: TrainingCheckpoint | None = None,
) -> TrainOutcome:
    """Train ``params`` of ``module`` (called as ``module(batch, generator=...) -> (loss, info)``).

    Only ``params`` have ``requires_grad`` during the loop; every parameter's flag is restored after
    it, so frozen modules stay frozen. ``after_step`` runs after every optimiser step (PackNet
    restores its frozen weights there). With ``checkpoint`` the loop continues from the last saved
    state that fits and saves one whenever ``checkpoint.due(step)``.
    """
    params = list(params)
    if not params:
        raise ValueError("nothing to train: no parameters given")
    chosen = {id(p) for p in params}
    saved_flags = {id(p): p.requires_grad for p in module.parameters()}
    saved_flags.update({id(p): p.requires_grad for p in params})
    for p in module.parameters():
        p.requires_grad_(id(p) in chosen)
    for p in params:
        p.requires_grad_(True)
    loop = _Loop(params, settings)
    resumed = None
    state = checkpoint.load() if checkpoint is not None else None
    if state is not None and loop.restore(state):
        resumed = loop.step
    first = loop.step
    was_training = module.training
    module.train()
    began = time.perf_counter()
    try:
        while loop.step < settings.steps:
            loss, _ = module(sample(loop.rng, settings.batch_size), generator=loop.generator)
            objective = loss
            if penalty is not None:
                term = penalty()
                loop.penalties.append(float(term.detach()))
                objective = loss + term
            loop.optimizer.zero_grad(set_to_none=True)
            objective.backward()
            if settings.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, settings.grad_clip)
            loop.optimizer.step()
            loop.schedule.step()
            if after_step is not None:
                after_step()
            loop.step += 1
            loop.losses.append(float(loss.detach()))
            if progress is not None:
                progress(phase, loop.step, settings.steps, loop.losses[-1])
            if checkpoint is not None and loop.step < settings.steps and checkpoint.due(loop.step):
                checkpoint.save(loop.state())
    finally:
        module.train(was_training)
        for p in list(module.parameters()) + params:
            p.requires_grad_(saved_flags[id(p)])
            p.grad = None
    seconds = time.perf_counter() - began
    done = loop.step - first
    return TrainOutcome(
        loss=float(np.mean(loop.losses[-LOSS_WINDOW:])),
        train_seconds=seconds,
        samples_per_second=done * settings.batch_size / seconds if done and seconds > 0 else 0.0,
        penalty=float(np.mean(loop.penalties[-LOSS_WINDOW:])) if loop.penalties else None,
        resumed_after_step=resumed,
        losses=loop.losses,
    )
