"""Continual-learning baselines behind one stage interface with CLARE: SeqFFT, SeqLoRA, ER, PackNet, EWC."""

from clare.baselines.base import ContinualMethod
from clare.baselines.clare_method import ClareMethod, OracleChunks, RoutedChunks
from clare.baselines.er import ExperienceReplay, ReplayBuffer
from clare.baselines.ewc import ElasticWeightConsolidation
from clare.baselines.packnet import PackNet
from clare.baselines.registry import METHODS, make_method
from clare.baselines.seqfft import SeqFFT
from clare.baselines.seqlora import LoRAAdapters, SeqLoRA
from clare.finetune import TrainSettings

__all__ = [
    "METHODS",
    "ClareMethod",
    "ContinualMethod",
    "ElasticWeightConsolidation",
    "ExperienceReplay",
    "LoRAAdapters",
    "OracleChunks",
    "PackNet",
    "ReplayBuffer",
    "RoutedChunks",
    "SeqFFT",
    "SeqLoRA",
    "TrainSettings",
    "make_method",
]
