"""Method names of ``clare bench run`` and how each is built from a pre-trained base."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from clare.baselines.base import ContinualMethod
from clare.baselines.clare_method import ClareMethod
from clare.baselines.er import ExperienceReplay
from clare.baselines.ewc import ElasticWeightConsolidation
from clare.baselines.packnet import PackNet
from clare.baselines.per_task import PerTaskFineTune
from clare.baselines.seqfft import SeqFFT
from clare.baselines.seqlora import SeqLoRA
from clare.continual import ClareConfig
from clare.finetune import TrainSettings
from clare.policy.modeling import FlowMatchingPolicy

METHODS: tuple[str, ...] = ("clare", "seqfft", "seqlora", "er", "er_bounded", "packnet", "ewc", "per_task_ft")
FINETUNE_LR = 1e-4  # whole-network fine-tuning of a pre-trained policy
LORA_LR = 1e-3  # low-rank branches start at zero and need a larger step
BOUNDED_REPLAY_EPISODES = 5  # er_bounded keeps this many demonstrations of each earlier task


def make_method(
    name: str,
    base: FlowMatchingPolicy,
    steps: int,
    seed: int,
    batch_size: int = 32,
    clare_overrides: dict[str, Any] | None = None,
) -> ContinualMethod:
    """``name`` on ``base`` (which it then owns and changes), training ``steps`` per stage.

    ``clare_overrides`` change CLARE's configuration (layer kind, widths, gamma...); its steps,
    batch and seed always come from the run, so every method trains alike.
    """
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    if clare_overrides and name != "clare":
        raise ValueError(f"CLARE configuration overrides apply to clare only, not {name}")
    if name == "clare":
        fixed = {
            "adapter_steps": steps,
            "discriminator_steps": steps,
            "adapter_batch": batch_size,
            "seed": seed,
        }
        clash = sorted(set(clare_overrides or {}) & set(fixed))
        if clash:
            raise ValueError(f"the run sets {clash} for every method; they cannot be overridden for CLARE")
        config = ClareConfig.preset("small", **{**(clare_overrides or {}), **fixed})
        return ClareMethod(base, config)
    settings = TrainSettings(steps=steps, batch_size=batch_size, lr=FINETUNE_LR, seed=seed)
    if name == "seqfft":
        return SeqFFT(base, settings)
    if name == "per_task_ft":
        return PerTaskFineTune(base, settings)
    if name == "seqlora":
        return SeqLoRA(base, replace(settings, lr=LORA_LR))
    if name == "er":
        return ExperienceReplay(base, settings)
    if name == "er_bounded":
        method = ExperienceReplay(base, settings, episodes_per_stage=BOUNDED_REPLAY_EPISODES)
        method.name = "er_bounded"
        return method
    if name == "packnet":
        return PackNet(base, settings)
    return ElasticWeightConsolidation(base, settings)
