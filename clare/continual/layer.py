"""One expandable layer under CLARE: the frozen module, its growing adapters and discriminators, the
link table between them, and the routing of Algorithm 2.

The frozen module stays where it is in the base policy (so the base saves and loads unchanged); a
forward hook adds the chosen adapter's output to it (Eq. 3).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import torch
from torch import nn

from clare.continual.adapters import make_adapter
from clare.continual.config import ClareConfig
from clare.continual.discriminators import Discriminator, StackedDiscriminators

NO_ADAPTER = -1


@dataclass
class LayerDecision:
    """The adapter each sample uses at one layer, and the evidence behind it.

    ``uniform`` is set when every sample uses the same adapter (always so at batch 1): then the
    layer runs just that adapter on the whole batch. Otherwise ``groups`` lists (adapter, sample
    indices) and each adapter runs once on its group.
    """

    adapter: torch.Tensor  # (B,) long, NO_ADAPTER where the frozen module runs alone
    uniform: int | None
    groups: list[tuple[int, torch.Tensor]] = field(default_factory=list)
    discriminator: torch.Tensor | None = None  # (B,) long, argmin of the errors
    errors: torch.Tensor | None = None  # (J, B)
    stack: StackedDiscriminators | None = None  # whose running statistics turn errors into z-scores

    @property
    def z_scores(self) -> torch.Tensor | None:
        """(J, B), computed when asked for: most calls (a robot's act) never read them."""
        if self.errors is None or self.stack is None:
            return None
        return self.stack.z_scores(self.errors)

    @classmethod
    def from_adapters(cls, adapter: torch.Tensor, **evidence: object) -> LayerDecision:
        if adapter.numel() == 1 or bool(adapter.min() == adapter.max()):
            return cls(adapter, int(adapter[0]), [], **evidence)  # type: ignore[arg-type]
        groups = [(int(k), (adapter == k).nonzero().squeeze(1)) for k in torch.unique(adapter).tolist()]
        return cls(adapter, None, groups, **evidence)  # type: ignore[arg-type]


@dataclass
class _Session:
    """One routing session of one layer: the decision, and for a uniform one the adapter it runs."""

    decision: LayerDecision | None = None
    uniform: bool = False
    adapter: nn.Module | None = None


class RoutingState(threading.local):
    """A layer's routing mode and open session, per thread, so concurrent requests do not mix."""

    def __init__(self) -> None:
        self.forced: int | None = None
        self.oracle_stages: torch.Tensor | None = None
        self.session: _Session | None = None
        self.capture: list[torch.Tensor] | None = None

    def __reduce__(self) -> tuple:
        return (RoutingState, ())


class ClareLayer(nn.Module):
    """Adapters and discriminators of one expandable ``nn.Linear`` (PEFT style, as a side branch).

    Routing modes (per thread, in ``routing``), set by ClarePolicy: ``forced`` (one adapter for
    every sample: training under a stage's links), ``oracle_stages`` (each sample routed by the stage
    it came from; diagnosis only), or neither (autonomous, Alg. 2). Inside a routing session the
    layer decides on its first call and reuses that decision, so a chunk is integrated with one
    consistent set of adapters.
    """

    def __init__(self, name: str, module: nn.Linear, config: ClareConfig) -> None:
        super().__init__()
        if not isinstance(module, nn.Linear):
            raise TypeError(f"expandable layer {name!r} must be an nn.Linear, got {type(module).__name__}")
        self.name = name
        self.config = config
        self.in_features = module.in_features
        self.out_features = module.out_features
        self.__dict__["frozen"] = module  # owned and saved by the base policy, not by this layer
        self.adapters = nn.ModuleList()
        self.discriminators = nn.ModuleList()
        self.adapter_stages: list[int] = []
        self.links: list[int] = []
        self.stepped = False  # set by ClarePolicy: inference inputs are (B, K, D), K integration steps
        self.__dict__["routing"] = RoutingState()
        self._stack: StackedDiscriminators | None = None
        self._links_tensor: torch.Tensor | None = None
        module.register_forward_hook(self._add_adapter_output)

    # growth --------------------------------------------------------------------------------------
    def add_adapter(self, stage: int) -> int:
        weight = self.frozen.weight
        adapter = make_adapter(self.in_features, self.out_features, self.config)
        self.adapters.append(adapter.to(device=weight.device, dtype=weight.dtype))
        self.adapter_stages.append(stage)
        return len(self.adapters) - 1

    def add_discriminator(self, link: int) -> int:
        if not 0 <= link < len(self.adapters):
            raise ValueError(f"layer {self.name!r}: no adapter {link} to link a discriminator to")
        weight = self.frozen.weight
        discriminator = Discriminator(self.in_features, self.config.discriminator_hidden)
        self.discriminators.append(discriminator.to(device=weight.device, dtype=weight.dtype))
        self.links.append(link)
        self.invalidate()
        return len(self.discriminators) - 1

    def invalidate(self) -> None:
        """Drop the stacks; the next routing call rebuilds them from the current discriminators."""
        self._stack = None
        self._links_tensor = None

    def _apply(self, fn, recurse=True):  # type: ignore[no-untyped-def]
        self.invalidate()
        return super()._apply(fn, recurse)

    # routing -------------------------------------------------------------------------------------
    def stacked(self) -> StackedDiscriminators:
        if self._stack is None:
            self._stack = StackedDiscriminators.adopt(list(self.discriminators))
        return self._stack

    def links_tensor(self, device: torch.device) -> torch.Tensor:
        if self._links_tensor is None or self._links_tensor.device != device:
            self._links_tensor = torch.tensor(self.links, dtype=torch.long, device=device)
        return self._links_tensor

    @torch.no_grad()
    def decide(self, x: torch.Tensor) -> LayerDecision:
        """Which adapter each sample of x (B, ..., D) uses, per the current routing mode."""
        batch = x.shape[0]
        state = self.routing
        if state.forced is not None:
            adapter = torch.full((batch,), state.forced, dtype=torch.long, device=x.device)
            return LayerDecision(adapter, state.forced)
        if not self.discriminators:
            return LayerDecision(
                torch.full((batch,), NO_ADAPTER, dtype=torch.long, device=x.device), NO_ADAPTER
            )
        stack = self.stacked()
        errors = stack.errors(x)
        chosen = errors.argmin(0)
        links = self.links_tensor(x.device)
        if state.oracle_stages is not None:
            stages = state.oracle_stages.to(x.device)
            if stages.shape != (batch,) or int(stages.min()) < 1 or int(stages.max()) > len(self.links):
                raise ValueError(f"oracle routing needs one stage in 1..{len(self.links)} per sample")
            adapter = links[stages - 1]
        else:
            adapter = links[chosen]
        return LayerDecision.from_adapters(adapter, discriminator=chosen, errors=errors, stack=stack)

    def routing_input(self, x: torch.Tensor) -> torch.Tensor:
        """What the discriminators see: x, or for a stepped layer's (B, K, D) the first step's (B, D),
        so a chunk is routed on the observation as the features of its stage were captured."""
        return x[:, 0] if self.stepped and x.dim() == 3 else x

    def _decision_for(self, x: torch.Tensor) -> LayerDecision:
        state = self.routing
        session = state.session
        if session is None:
            return self.decide(self.routing_input(x))
        if session.decision is None:
            routed = self.routing_input(x)
            if state.capture is not None:
                state.capture.append(routed.detach())
            decision = session.decision = self.decide(routed)
            if decision.uniform is not None:
                session.uniform = True
                session.adapter = None if decision.uniform == NO_ADAPTER else self.adapters[decision.uniform]
        decision = session.decision
        if decision.adapter.shape[0] != x.shape[0]:
            raise RuntimeError(
                f"layer {self.name!r} routed a batch of {decision.adapter.shape[0]} in this session, "
                f"then got a batch of {x.shape[0]}"
            )
        return decision

    def delta(self, x: torch.Tensor, decision: LayerDecision) -> torch.Tensor | None:
        """The chosen adapters' output, one adapter call per group of samples, or None for none."""
        if decision.uniform is not None:
            return None if decision.uniform == NO_ADAPTER else self.adapters[decision.uniform](x)
        out = None
        for k, index in decision.groups:
            if k == NO_ADAPTER:
                continue
            part = self.adapters[k](x.index_select(0, index))
            if out is None:
                out = part.new_zeros((x.shape[0], *part.shape[1:]))
            out = out.index_copy(0, index, part)
        return out

    def _add_adapter_output(self, module: nn.Module, args: tuple, output: torch.Tensor) -> torch.Tensor:
        x = args[0]
        session = self.routing.session
        if session is None or not session.uniform or session.decision.adapter.shape[0] != x.shape[0]:
            decision = self._decision_for(x)
            if session is None or not session.uniform:
                delta = self.delta(x, decision)
                return output if delta is None else output + delta
        # a uniform decision in a session (always so at batch 1): one adapter, no further lookups
        adapter = session.adapter
        return output if adapter is None else output + adapter(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.frozen(x)

    # bookkeeping ---------------------------------------------------------------------------------
    def adapters_of_stage(self, stage: int) -> list[int]:
        return [k for k, s in enumerate(self.adapter_stages) if s == stage]

    def extra_repr(self) -> str:
        return f"{self.name}: {self.in_features}->{self.out_features}, links={self.links}"
