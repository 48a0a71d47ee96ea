"""Method names of ``clare bench run`` and how each is built from a pre-trained base."""

from __future__ import annotations

from dataclasses import replace

from clare.baselines.base import ContinualMethod, TrainSettings
from clare.baselines.clare_method import ClareMethod
from clare.baselines.er import ExperienceReplay
from clare.baselines.ewc import ElasticWeightConsolidation
from clare.baselines.packnet import PackNet
from clare.baselines.seqfft import SeqFFT
from clare.baselines.seqlora import SeqLoRA
from clare.continual import ClareConfig
from clare.policy.modeling import FlowMatchingPolicy

METHODS: tuple[str, ...] = ("clare", "seqfft", "seqlora", "er", "packnet", "ewc")
FINETUNE_LR = 1e-4  # whole-network fine-tuning of a pre-trained policy
LORA_LR = 1e-3  # low-rank branches start at zero and need a larger step


def make_method(
    name: str, base: FlowMatchingPolicy, steps: int, seed: int, batch_size: int = 32
) -> ContinualMethod:
    """``name`` on ``base`` (which it then owns and changes), training ``steps`` per stage."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    if name == "clare":
        config = ClareConfig.preset(
            "small", adapter_steps=steps, discriminator_steps=steps, adapter_batch=batch_size, seed=seed
        )
        return ClareMethod(base, config)
    settings = TrainSettings(steps=steps, batch_size=batch_size, lr=FINETUNE_LR, seed=seed)
    if name == "seqfft":
        return SeqFFT(base, settings)
    if name == "seqlora":
        return SeqLoRA(base, replace(settings, lr=LORA_LR))
    if name == "er":
        return ExperienceReplay(base, settings)
    if name == "packnet":
        return PackNet(base, settings)
    return ElasticWeightConsolidation(base, settings)
