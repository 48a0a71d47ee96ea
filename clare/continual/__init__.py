"""CLARE (paper Sec. IV-B..D): adapters, discriminators, dynamic expansion and autonomous routing."""

from clare.continual.checkpoint import CheckpointError, load_version, save_base, save_stage
from clare.continual.config import ClareConfig
from clare.continual.expansion import LayerDecisionPlan, LayerEvidence, plan_expansion
from clare.continual.layer import ClareLayer
from clare.continual.policy import ClarePolicy
from clare.continual.record import LayerRecord, StageRecord
from clare.continual.report import RoutingReport
from clare.continual.routing import NO_ADAPTER, NOVELTY_Z, LayerDecision
from clare.continual.trainer import collect_features, run_stage

__all__ = [
    "NOVELTY_Z",
    "NO_ADAPTER",
    "CheckpointError",
    "ClareConfig",
    "ClareLayer",
    "ClarePolicy",
    "LayerDecision",
    "LayerDecisionPlan",
    "LayerEvidence",
    "LayerRecord",
    "RoutingReport",
    "StageRecord",
    "collect_features",
    "load_version",
    "plan_expansion",
    "run_stage",
    "save_base",
    "save_stage",
]
