"""ClarePolicy: a frozen base policy whose expandable layers carry CLARE's adapters and discriminators."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any, Unpack

import torch
from torch import nn

from clare.continual.config import ClareConfig
from clare.continual.discriminators import effective_std
from clare.continual.expansion import LayerDecisionPlan
from clare.continual.layer import ClareLayer
from clare.continual.report import RoutingReport
from clare.continual.routing import Session, SessionShare
from clare.continual.shared_routing import SharedInputGroup
from clare.policy.modeling import Sampling

Batch = Mapping[str, Any]


def _key(name: str) -> str:
    return name.replace(".", "__")


def target_layers(base: nn.Module, config: ClareConfig) -> dict[str, nn.Linear]:
    """The base's modules that ``config`` places adapters on, by module path, shallow to deep (the
    base's own order); ValueError when the placement matches nothing or a module that is no Linear."""
    modules = dict(base.named_modules())
    chosen = {path: modules[path] for path in config.targets(path for path in modules if path)}
    wrong = [
        f"{path} ({type(module).__name__})"
        for path, module in chosen.items()
        if not isinstance(module, nn.Linear)
    ]
    if wrong:
        raise ValueError(f"adapters go on Linear modules only; the placement matches {wrong}")
    return chosen  # type: ignore[return-value]


class ClarePolicy(nn.Module):
    """The base policy plus side branches; it learns stage by stage and routes without task labels.

    The base is frozen at construction and never trained again. Each expandable layer (a
    ``ClareLayer``) holds the adapters and discriminators added so far. Inference opens a routing
    session so every layer picks its adapter once per observation (Alg. 2) and keeps it for all
    integration steps.
    """

    def __init__(self, base: nn.Module, config: ClareConfig) -> None:
        super().__init__()
        self.base = base
        self.config = config
        base.requires_grad_(False)
        modules = target_layers(base, config)
        self.layers = nn.ModuleDict({_key(name): ClareLayer(name, m, config) for name, m in modules.items()})
        stepped = set(getattr(base, "step_batched_layers", list)())
        for layer in self.expandable():
            layer.stepped = layer.name in stepped
        # the step-batched layers (the AdaLN modulations) all read the conditioning vector
        self.groups: list[SharedInputGroup] = []
        by_width: dict[int, list[ClareLayer]] = {}
        for layer in self.expandable():
            if layer.stepped:
                by_width.setdefault(layer.in_features, []).append(layer)
        for members in by_width.values():
            if len(members) > 1:
                group = SharedInputGroup(members)
                self.groups.append(group)
                for layer in members:
                    layer.__dict__["group"] = group
        self.num_stages = 0

    # structure -----------------------------------------------------------------------------------
    @property
    def layer_names(self) -> list[str]:
        return [layer.name for layer in self.expandable()]

    def expandable(self) -> list[ClareLayer]:
        """The wrapped layers, shallow to deep."""
        return list(self.layers.values())  # type: ignore[arg-type]

    def layer(self, name: str) -> ClareLayer:
        return self.layers[_key(name)]  # type: ignore[return-value]

    def stage_links(self, stage: int) -> dict[str, int]:
        """Per layer, the adapter linked to stage ``stage``'s discriminator (the stage's own route)."""
        if not 1 <= stage <= self.num_stages:
            raise ValueError(f"stage {stage} does not exist (the model has {self.num_stages} stages)")
        return {layer.name: layer.link_of(stage) for layer in self.expandable()}

    def grow(self, stage: int, plans: Mapping[str, LayerDecisionPlan]) -> None:
        """Add stage ``stage``'s adapters and discriminators as ``plans`` say (see plan_expansion)."""
        if stage != self.num_stages + 1:
            raise ValueError(f"the next stage is {self.num_stages + 1}, not {stage}")
        if set(plans) != set(self.layer_names):
            raise ValueError(f"a plan is needed for exactly the layers {self.layer_names}")
        for layer in self.expandable():
            plan = plans[layer.name]
            layer.add_stage(stage, plan.expand, plan.link)
        self.num_stages = stage

    def shrink(self, stage: int) -> None:
        """Remove the last stage again (after a failed stage), leaving the model as it was."""
        if stage != self.num_stages or stage < 1:
            raise ValueError(f"only the last stage ({self.num_stages}) can be removed, not {stage}")
        for layer in self.expandable():
            layer.remove_stage(stage)
        self.num_stages = stage - 1

    def stage_modules(self, stage: int) -> dict[str, nn.Module]:
        """Every module stage ``stage`` added, by its path in this model's state dict."""
        if not 1 <= stage <= self.num_stages:
            raise ValueError(f"stage {stage} does not exist (the model has {self.num_stages} stages)")
        return {
            f"layers.{key}.{path}": module
            for key, layer in self.layers.items()
            for path, module in layer.stage_modules(stage).items()  # type: ignore[operator]
        }

    # routing modes -------------------------------------------------------------------------------
    @contextmanager
    def forced_routing(self, links: Mapping[str, int]) -> Iterator[None]:
        """Every sample uses ``links[layer]`` at each layer (training under a stage's links)."""
        if set(links) != set(self.layer_names):
            raise ValueError(f"forced routing needs an adapter for exactly the layers {self.layer_names}")
        for layer in self.expandable():
            if not 0 <= links[layer.name] < len(layer.adapters):
                raise ValueError(f"layer {layer.name!r} has no adapter {links[layer.name]}")
            layer.routing.forced = links[layer.name]
        try:
            yield
        finally:
            for layer in self.expandable():
                layer.routing.forced = None

    @contextmanager
    def oracle_routing(self, stages: torch.Tensor) -> Iterator[None]:
        """Each sample uses the adapters of the stage (1-based, (B,)) it came from; diagnosis only."""
        for layer in self.expandable():
            layer.routing.oracle_stages = stages
        try:
            yield
        finally:
            for layer in self.expandable():
                layer.routing.oracle_stages = None

    @contextmanager
    def routing_session(self) -> Iterator[dict[str, Session]]:
        """Within it each layer routes on its first call and reuses that choice afterwards."""
        layers = self.expandable()
        if any(layer.routing.session is not None for layer in layers):
            raise RuntimeError("a routing session is already open")
        sessions = {layer.name: Session() for layer in layers}
        for group in self.groups:
            share = SessionShare()
            for member in group.layers:
                sessions[member.name].share = share
        for layer in layers:
            layer.routing.session = sessions[layer.name]
        try:
            yield sessions
        finally:
            for layer in layers:
                layer.routing.session = None

    @contextmanager
    def capturing(self) -> Iterator[dict[str, list[torch.Tensor]]]:
        """Record each layer's input on its routing call (the features its discriminators see)."""
        captured: dict[str, list[torch.Tensor]] = {name: [] for name in self.layer_names}
        for layer in self.expandable():
            layer.routing.capture = captured[layer.name]
        try:
            yield captured
        finally:
            for layer in self.expandable():
                layer.routing.capture = None

    # policy API ----------------------------------------------------------------------------------
    def forward(
        self, batch: Batch, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """The base's flow-matching loss with the adapters of the current routing mode."""
        return self.base(batch, generator=generator)

    @torch.no_grad()
    def predict_with_routing(
        self, batch: Batch, **sampling: Unpack[Sampling]
    ) -> tuple[torch.Tensor, RoutingReport]:
        """An action chunk (B, H, A) and, per layer, which discriminator and adapter each sample used;
        ``sampling`` as the base's ``predict_action_chunk`` takes it.

        Each sample is routed on its own observation; with ``seeds`` (one per sample) each also gets the
        noise a call on it alone would, so a batch of requests answers each as if it were alone."""
        with self.routing_session() as sessions:
            chunk = self.base.predict_action_chunk(batch, **sampling)
        decisions = {name: s.decision for name, s in sessions.items() if s.decision is not None}
        return chunk, RoutingReport(decisions, self.config.novelty_z, self.config.instruction_distance)

    @torch.no_grad()
    def predict_action_chunk(self, batch: Batch, **sampling: Unpack[Sampling]) -> torch.Tensor:
        """The chunk of ``predict_with_routing`` without its report."""
        chunk, _ = self.predict_with_routing(batch, **sampling)
        return chunk

    @torch.no_grad()
    def select_action(self, batch: Batch, *, seed: int | None = None) -> torch.Tensor:
        """The next action from the base's queue; a refill routes once for its whole chunk."""
        with self.routing_session():
            return self.base.select_action(batch, seed=seed)

    def reset(self) -> None:
        self.base.reset()

    # sizes ---------------------------------------------------------------------------------------
    def describe(self) -> dict[str, Any]:
        """JSON-ready inventory per layer: adapters (stage, size) and discriminators (stage, link,
        auxiliary or not, running statistics), for listings that need no stage records."""
        layers = {}
        for layer in self.expandable():
            adapters = [
                {
                    "index": k,
                    "stage": stage,
                    "parameters": sum(p.numel() for p in layer.adapters[k].parameters()),
                }
                for k, stage in enumerate(layer.adapter_stages)
            ]
            discriminators = []
            for stage in range(1, layer.num_stages + 1):
                discriminator = layer.discriminator_of(stage)
                mean, std = discriminator.error_mean, discriminator.error_std
                discriminators.append(
                    {
                        "index": stage - 1,
                        "stage": stage,
                        "adapter": layer.link_of(stage),
                        "auxiliary": layer.is_auxiliary(stage),
                        "error_mean": float(mean),
                        "error_std": float(std),
                        "error_std_effective": float(effective_std(mean, std, self.config.std_floor_ratio)),
                    }
                )
            layers[layer.name] = {"adapters": adapters, "discriminators": discriminators}
        return {"num_stages": self.num_stages, "layers": layers}

    def stage_parameters(self, stage: int) -> dict[str, tuple[int, int]]:
        """Per layer, (adapter, discriminator) parameter counts added at ``stage``."""
        counts = {}
        for layer in self.expandable():
            adapters = sum(
                p.numel() for k in layer.adapters_of_stage(stage) for p in layer.adapters[k].parameters()
            )
            discriminator = sum(p.numel() for p in layer.discriminator_of(stage).parameters())
            counts[layer.name] = (adapters, discriminator)
        return counts
