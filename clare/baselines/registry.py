"""Continual-learning methods by name: what ``clare bench run --method`` accepts and how each is built.

Each method registers itself here once, with a one-line summary and a builder from the pre-trained
base and the run's shared settings, so adding a baseline is one entry and its name lives in one place.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from clare.baselines.base import ContinualMethod
from clare.baselines.clare_method import ClareMethod
from clare.baselines.er import ExperienceReplay
from clare.baselines.ewc import ElasticWeightConsolidation
from clare.baselines.packnet import PackNet
from clare.baselines.per_task_ref import PerTaskReference
from clare.baselines.seqfft import SeqFFT
from clare.baselines.seqlora import SeqLoRA
from clare.baselines.zero_shot import ZeroShot
from clare.bench.labels import BOUNDED_REPLAY_EPISODES, canonical_name, method_label
from clare.continual import ClareConfig
from clare.finetune import TrainSettings
from clare.policy.modeling import FlowMatchingPolicy

__all__ = [
    "BOUNDED_REPLAY_EPISODES",
    "METHODS",
    "REGISTRY",
    "MethodSettings",
    "MethodSpec",
    "canonical_name",
    "make_method",
    "method_label",
]

FINETUNE_LR = 1e-4  # whole-network fine-tuning of a pre-trained policy
LORA_LR = 1e-3  # low-rank branches start at zero and need a larger step


@dataclass(frozen=True)
class MethodSettings:
    """What every method of one run shares: steps, batch and seed, and the options of single methods."""

    steps: int
    seed: int
    batch_size: int = 32
    clare: dict[str, Any] = field(default_factory=dict)  # ClareConfig fields to change (clare only)
    replay_episodes: int | None = None  # demonstrations kept per earlier task (er_bounded only)

    def train(self, lr: float = FINETUNE_LR) -> TrainSettings:
        return TrainSettings(steps=self.steps, batch_size=self.batch_size, lr=lr, seed=self.seed)


Builder = Callable[[FlowMatchingPolicy, MethodSettings], ContinualMethod]


@dataclass(frozen=True)
class MethodSpec:
    name: str
    summary: str
    build: Builder


REGISTRY: dict[str, MethodSpec] = {}


def register(name: str, summary: str) -> Callable[[Builder], Builder]:
    def add(build: Builder) -> Builder:
        if name in REGISTRY:
            raise ValueError(f"method {name!r} is registered twice")
        REGISTRY[name] = MethodSpec(name, summary, build)
        return build

    return add


@register("clare", "CLARE: adapters where the data is unfamiliar, routed by autoencoder discriminators")
def _clare(base: FlowMatchingPolicy, run: MethodSettings) -> ContinualMethod:
    fixed = {"adapter_steps": run.steps, "discriminator_steps": run.steps, "adapter_batch": run.batch_size}
    clash = sorted(set(run.clare) & {*fixed, "seed"})
    if clash:
        raise ValueError(f"the run sets {clash} for every method; they cannot be overridden for CLARE")
    return ClareMethod(base, ClareConfig.preset("small", **{**run.clare, **fixed, "seed": run.seed}))


@register("seqfft", "sequential full fine-tuning")
def _seqfft(base: FlowMatchingPolicy, run: MethodSettings) -> ContinualMethod:
    return SeqFFT(base, run.train())


@register("seqlora", "sequential LoRA on every linear, merged after each stage")
def _seqlora(base: FlowMatchingPolicy, run: MethodSettings) -> ContinualMethod:
    return SeqLoRA(base, run.train(LORA_LR))


@register("er", "experience replay as the paper runs it: half of each batch from all earlier data")
def _er(base: FlowMatchingPolicy, run: MethodSettings) -> ContinualMethod:
    return ExperienceReplay(base, run.train())


@register("er_bounded", "experience replay keeping --replay-episodes demonstrations per earlier task")
def _er_bounded(base: FlowMatchingPolicy, run: MethodSettings) -> ContinualMethod:
    episodes = run.replay_episodes if run.replay_episodes is not None else BOUNDED_REPLAY_EPISODES
    method = ExperienceReplay(base, run.train(), episodes_per_stage=episodes)
    method.name = "er_bounded"
    return method


@register("packnet", "PackNet: prune and freeze a share of the weights per task")
def _packnet(base: FlowMatchingPolicy, run: MethodSettings) -> ContinualMethod:
    return PackNet(base, run.train())


@register("ewc", "elastic weight consolidation")
def _ewc(base: FlowMatchingPolicy, run: MethodSettings) -> ContinualMethod:
    return ElasticWeightConsolidation(base, run.train())


@register("per_task_ref", "per-task reference: the base fine-tuned afresh on each task alone")
def _per_task_ref(base: FlowMatchingPolicy, run: MethodSettings) -> ContinualMethod:
    return PerTaskReference(base, run.train())


@register("zero_shot", "the pre-trained base, unchanged")
def _zero_shot(base: FlowMatchingPolicy, run: MethodSettings) -> ContinualMethod:
    return ZeroShot(base, run.train())


METHODS: tuple[str, ...] = tuple(REGISTRY)


def make_method(name: str, base: FlowMatchingPolicy, run: MethodSettings) -> ContinualMethod:
    """``name`` on ``base`` (which it then owns and changes), with the run's shared settings."""
    spec = REGISTRY.get(name)
    if spec is None:
        raise ValueError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    if run.clare and name != "clare":
        raise ValueError(f"CLARE configuration overrides apply to clare only, not {name}")
    if run.replay_episodes is not None and name != "er_bounded":
        raise ValueError(f"--replay-episodes applies to er_bounded only, not {name}")
    return spec.build(base, run)
