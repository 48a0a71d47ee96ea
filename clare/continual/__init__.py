"""CLARE (paper Sec. IV-B..D): adapters, discriminators, dynamic expansion and autonomous routing.

The names below load on first use (PEP 562): a module that needs only the configuration
(``clare.continual.config``, as the service's registry tables do) does not import torch with it."""

from __future__ import annotations

from typing import TYPE_CHECKING

from clare.lazy import lazy_exports

if TYPE_CHECKING:
    from clare.continual.checkpoint import load_version, save_base, save_stage
    from clare.continual.config import ClareConfig
    from clare.continual.errors import CheckpointError
    from clare.continual.expansion import LayerDecisionPlan, LayerEvidence, plan_expansion
    from clare.continual.layer import ClareLayer
    from clare.continual.novelty import NOVELTY_Z
    from clare.continual.policy import ClarePolicy
    from clare.continual.record import LayerRecord, StageRecord
    from clare.continual.report import RoutingReport
    from clare.continual.routing import NO_ADAPTER, LayerDecision
    from clare.continual.trainer import collect_features, run_stage

_EXPORTS = {
    "CheckpointError": "errors",
    "ClareConfig": "config",
    "ClareLayer": "layer",
    "ClarePolicy": "policy",
    "LayerDecision": "routing",
    "LayerDecisionPlan": "expansion",
    "LayerEvidence": "expansion",
    "LayerRecord": "record",
    "NOVELTY_Z": "novelty",
    "NO_ADAPTER": "routing",
    "RoutingReport": "report",
    "StageRecord": "record",
    "collect_features": "trainer",
    "load_version": "checkpoint",
    "plan_expansion": "expansion",
    "run_stage": "trainer",
    "save_base": "checkpoint",
    "save_stage": "checkpoint",
}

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


__getattr__ = lazy_exports(__name__, _EXPORTS)
