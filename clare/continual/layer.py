"""One expandable layer under CLARE: the frozen module, its growing adapters and discriminators, and
the link table between them, all keyed by the stage that added them.

The frozen module stays where it is in the base policy (so the base saves and loads unchanged); a
forward hook adds the output of the adapter that routing (``clare.continual.routing``) chose (Eq. 3).
"""

from __future__ import annotations

import torch
from torch import nn

from clare.continual.adapters import make_adapter
from clare.continual.config import ClareConfig, reads_observation_only
from clare.continual.discriminators import Discriminator
from clare.continual.routing import NO_ADAPTER, LayerDecision, RoutingState, route
from clare.continual.stack import StackedDiscriminators

# An adapter runs on at least this many rows of its group (the first repeated): below it the CPU's
# matrix kernels round differently, and a sample's answer would depend on how many others share its
# adapter (clare.sim.rollout.MIN_ROWS says why that matters).
MIN_GROUP_ROWS = 8


class ClareLayer(nn.Module):
    """Adapters and discriminators of one expandable ``nn.Linear`` (PEFT style, as a side branch).

    Stage n (1-based) adds exactly one discriminator, ``discriminator_of(n)``, linked to adapter
    ``link_of(n)``, and at most one adapter (``adapters_of_stage(n)``). Routing modes (per thread, in
    ``routing``), set by ClarePolicy: ``forced`` (one adapter for every sample: training under a
    stage's links), ``oracle_stages`` (each sample routed by the stage it came from; diagnosis
    only), or neither (autonomous, Alg. 2). Inside a routing session the layer decides on its first
    call and reuses that decision, so a chunk is integrated with one consistent set of adapters.
    """

    def __init__(self, name: str, module: nn.Linear, config: ClareConfig) -> None:
        super().__init__()
        if not isinstance(module, nn.Linear):
            raise TypeError(f"expandable layer {name!r} must be an nn.Linear, got {type(module).__name__}")
        self.name = name
        self.config = config
        self.observation_only = reads_observation_only(name)  # the frames' evidence of novelty
        self.in_features = module.in_features
        self.out_features = module.out_features
        self.__dict__["frozen"] = module  # owned and saved by the base policy, not by this layer
        self.adapters = nn.ModuleList()
        self.discriminators = nn.ModuleList()
        self.adapter_stages: list[int] = []
        self.links: list[int] = []
        self.stepped = False  # set by ClarePolicy: inference inputs are (B, K, D), K integration steps
        # set by ClarePolicy: the layers that read the same input and route in one call with this one
        self.__dict__["group"] = None
        self.__dict__["routing"] = RoutingState()
        self._stack: StackedDiscriminators | None = None
        self._links_tensor: torch.Tensor | None = None
        self._near_constant: bool | None = None
        module.register_forward_hook(self._add_adapter_output)
        # loading with assign=True replaces parameters: stack them again (an in-place load needs not,
        # the stack's version counter sees it, but stacking again costs one copy)
        self.register_load_state_dict_post_hook(lambda layer, _: layer.invalidate())

    def __getstate__(self) -> dict:
        """A copy (``copy.deepcopy``, pickling) stacks its own discriminators again: a parameter's
        copy is its own tensor, no longer a view of the copied stack."""
        state = dict(self.__dict__)
        state.update(_stack=None, _links_tensor=None, _near_constant=None)
        return state

    # stages --------------------------------------------------------------------------------------
    @property
    def num_stages(self) -> int:
        return len(self.discriminators)

    def _check_stage(self, stage: int) -> None:
        if not 1 <= stage <= self.num_stages:
            raise ValueError(f"layer {self.name!r} has no stage {stage} (it has {self.num_stages})")

    def discriminator_of(self, stage: int) -> Discriminator:
        self._check_stage(stage)
        return self.discriminators[stage - 1]  # type: ignore[return-value]

    def link_of(self, stage: int) -> int:
        """The adapter stage ``stage``'s discriminator routes to."""
        self._check_stage(stage)
        return self.links[stage - 1]

    def adapters_of_stage(self, stage: int) -> list[int]:
        return [k for k, s in enumerate(self.adapter_stages) if s == stage]

    def stage_modules(self, stage: int) -> dict[str, nn.Module]:
        """Stage ``stage``'s own modules by their state-dict path below this layer."""
        modules: dict[str, nn.Module] = {
            f"adapters.{k}": self.adapters[k] for k in self.adapters_of_stage(stage)
        }
        modules[f"discriminators.{stage - 1}"] = self.discriminator_of(stage)
        return modules

    def is_auxiliary(self, stage: int) -> bool:
        """Stage ``stage``'s discriminator links to an adapter an earlier stage added."""
        return self.adapter_stages[self.link_of(stage)] != stage

    # growth --------------------------------------------------------------------------------------
    def add_stage(self, stage: int, expand: bool, link: int) -> int:
        """Stage ``stage``'s discriminator, and with ``expand`` a new adapter it links to; the link."""
        if stage != self.num_stages + 1:
            raise ValueError(f"layer {self.name!r}: the next stage is {self.num_stages + 1}, not {stage}")
        weight = self.frozen.weight
        if expand:
            adapter = make_adapter(self.name, self.in_features, self.out_features, self.config)
            self.adapters.append(adapter.to(device=weight.device, dtype=weight.dtype))
            self.adapter_stages.append(stage)
            if link != len(self.adapters) - 1:
                raise ValueError(f"layer {self.name!r}: planned adapter {link}, got {len(self.adapters) - 1}")
        elif not 0 <= link < len(self.adapters):
            raise ValueError(f"layer {self.name!r}: no adapter {link} to link a discriminator to")
        discriminator = Discriminator(
            self.in_features, self.config.hidden_for(self.name), self.config.discriminator_bottleneck
        )
        self.discriminators.append(discriminator.to(device=weight.device, dtype=weight.dtype))
        self.links.append(link)
        self.invalidate()
        return link

    def remove_stage(self, stage: int) -> None:
        """Remove the last stage's modules again (after a failed stage)."""
        if stage != self.num_stages or stage < 1:
            raise ValueError(f"layer {self.name!r}: only its last stage ({self.num_stages}) can be removed")
        for index in reversed(self.adapters_of_stage(stage)):
            del self.adapters[index]
            del self.adapter_stages[index]
        del self.discriminators[stage - 1]
        del self.links[stage - 1]
        self.invalidate()

    def invalidate(self) -> None:
        """Drop the stacks; the next routing call rebuilds them from the current discriminators."""
        if self.group is not None:
            self.group.invalidate()  # the group's stack holds this layer's discriminators too
        else:
            self.forget_stack()

    def forget_stack(self) -> None:
        self._stack = None
        self._links_tensor = None
        self._near_constant = None

    def _apply(self, fn, recurse=True):  # type: ignore[no-untyped-def]
        self.invalidate()
        return super()._apply(fn, recurse)

    # routing -------------------------------------------------------------------------------------
    def stacked(self) -> StackedDiscriminators:
        if self._stack is None:
            group = self.group
            self._stack = (
                group.member_stack(self)
                if group is not None
                else StackedDiscriminators.adopt(list(self.discriminators))
            )
        return self._stack

    def near_constant(self) -> bool:
        """Every stage fed this layer a (nearly) constant input (see discriminators.near_constant)."""
        if self._near_constant is None:
            self._near_constant = bool(self.discriminators) and self.stacked().near_constant()
        return self._near_constant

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
        return route(
            self.stacked(),
            self.links_tensor(x.device),
            x,
            self.config.std_floor_ratio,
            self.near_constant(),
            state.oracle_stages,
            self.observation_only,
        )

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
            decision = None
            if session.share is not None and state.forced is None and state.oracle_stages is None:
                decision = self.group.decide(self, routed, session.share)
            decision = session.decision = decision or self.decide(routed)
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
        """The chosen adapters' output, one adapter call per group of samples, or None for none.

        A group of fewer than MIN_GROUP_ROWS samples runs padded to that many, so each sample's output
        is the same whatever else shares the batch."""
        if decision.uniform is not None:
            return None if decision.uniform == NO_ADAPTER else self.adapters[decision.uniform](x)
        out = None
        for k, index in decision.groups:
            if k == NO_ADAPTER:
                continue
            rows = x.index_select(0, index)
            if rows.shape[0] < MIN_GROUP_ROWS:
                pad = rows[:1].expand(MIN_GROUP_ROWS - rows.shape[0], *rows.shape[1:])
                part = self.adapters[k](torch.cat([rows, pad]))[: index.numel()]
            else:
                part = self.adapters[k](rows)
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

    def extra_repr(self) -> str:
        return f"{self.name}: {self.in_features}->{self.out_features}, links={self.links}"
