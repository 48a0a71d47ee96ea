"""Continual-learning baselines behind one stage interface with CLARE: SeqFFT, SeqLoRA, ER, PackNet, EWC,
the per-task reference and zero-shot."""

from clare.baselines.base import ContinualMethod
from clare.baselines.clare_method import ClareMethod, OracleChunks, RoutedChunks
from clare.baselines.er import ExperienceReplay, ReplayBuffer
from clare.baselines.ewc import ElasticWeightConsolidation
from clare.baselines.packnet import PackNet
from clare.baselines.per_task_ref import PerTaskReference
from clare.baselines.registry import (
    METHODS,
    REGISTRY,
    MethodSettings,
    canonical_name,
    make_method,
    method_label,
)
from clare.baselines.seqfft import SeqFFT
from clare.baselines.seqlora import LoRAAdapters, SeqLoRA
from clare.baselines.zero_shot import ZeroShot
from clare.finetune import TrainSettings

__all__ = [
    "METHODS",
    "REGISTRY",
    "ClareMethod",
    "ContinualMethod",
    "ElasticWeightConsolidation",
    "ExperienceReplay",
    "LoRAAdapters",
    "MethodSettings",
    "OracleChunks",
    "PackNet",
    "PerTaskReference",
    "ReplayBuffer",
    "RoutedChunks",
    "SeqFFT",
    "SeqLoRA",
    "TrainSettings",
    "ZeroShot",
    "canonical_name",
    "make_method",
    "method_label",
]
