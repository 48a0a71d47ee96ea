"""Routing several layers that read the same input with one batched discriminator call.

Every AdaLN modulation of the decoder reads the same conditioning vector, so in a routing session
their discriminators all score one input. Scored layer by layer, each costs a chain of small
batched matmuls whose fixed cost dominates at batch 1 (about 120 us a layer against a 42 ms call on
the CPU: docs/results/routing_overhead.md). A ``SharedInputGroup`` stacks the discriminators of all
its layers into one ``StackedDiscriminators`` and scores them together the first time one of its
layers routes in a session; the others take their decisions from that call when their input is
exactly the same tensor value (``torch.equal``), and route alone otherwise. Each layer's decision
is what ``route`` alone would give it: the same argmin (each certified to be the per-discriminator
one, ``StackedDiscriminators.certify``), the same link (Alg. 2 per layer).

The group's stack is the storage of its layers' discriminators: it adopts them all
(``StackedDiscriminators.adopt``), and each layer's own stack is a slice of it, so an in-place change
(training, loading, statistics) shows in both at once; a layer that adds or removes a discriminator
invalidates the group, which stacks them again on the next call.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

from clare.continual.discriminators import Discriminator
from clare.continual.routing import LayerDecision, SessionShare, route_errors
from clare.continual.stack import StackedDiscriminators

if TYPE_CHECKING:
    from clare.continual.layer import ClareLayer


def _same_shapes(discriminators: Sequence[Discriminator]) -> bool:
    first = discriminators[0]
    shapes = [(linear.weight.shape, linear.weight.dtype, linear.weight.device) for linear in first.linears]
    return all(
        list(d.relu) == list(first.relu)
        and [(linear.weight.shape, linear.weight.dtype, linear.weight.device) for linear in d.linears]
        == shapes
        for d in discriminators[1:]
    )


class SharedInputGroup:
    """Layers (shallow to deep) whose routing inputs are the same in every call."""

    def __init__(self, layers: Sequence[ClareLayer]) -> None:
        self.layers = list(layers)
        self._lock = threading.Lock()
        self._fused: StackedDiscriminators | None = None
        self._slices: dict[str, StackedDiscriminators] = {}

    def __getstate__(self) -> dict:
        """A copy (``copy.deepcopy`` of the policy) gets its own lock and stacks again: a copied
        parameter is its own tensor, no longer a view of the copied stack."""
        state = dict(self.__dict__)
        del state["_lock"]
        state.update(_fused=None, _slices={})
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def invalidate(self) -> None:
        """A member's discriminators changed: every member stacks again, through the group."""
        with self._lock:
            self._fused, self._slices = None, {}
        for layer in self.layers:
            layer.forget_stack()

    def member_stack(self, layer: ClareLayer) -> StackedDiscriminators:
        """``layer``'s stack: its slice of the group's, or its own where the group cannot stack."""
        with self._lock:
            if not self._slices:
                discriminators = [d for member in self.layers for d in member.discriminators]
                counts = [len(member.discriminators) for member in self.layers]
                if min(counts) > 0 and _same_shapes(discriminators):
                    self._fused = StackedDiscriminators.adopt(discriminators)
                    start = 0
                    for member, count in zip(self.layers, counts, strict=True):
                        self._slices[member.name] = self._fused.slice(start, start + count)
                        start += count
            stack = self._slices.get(layer.name)
        return stack if stack is not None else StackedDiscriminators.adopt(list(layer.discriminators))

    def decide(self, layer: ClareLayer, x: torch.Tensor, share: SessionShare) -> LayerDecision | None:
        """``layer``'s decision on ``x`` from the session's group call (made now if it was not), or
        None where the group cannot decide for it (another input, or discriminators of another shape)."""
        if share.input is not None:
            decision = share.decisions.pop(layer.name, None)
            if decision is not None and share.input.shape == x.shape and torch.equal(share.input, x):
                return decision
            return None
        if any(not member.discriminators for member in self.layers):
            return None
        stacks = [member.stacked() for member in self.layers]
        fused = self._fused
        if fused is None or any(
            stack is not self._slices.get(m.name) for m, stack in zip(self.layers, stacks, strict=True)
        ):
            return None
        parts = fused.certified(x, [len(stack) for stack in stacks])
        share.input = x
        for member, stack, errors in zip(self.layers, stacks, parts, strict=True):
            share.decisions[member.name] = route_errors(
                errors,
                stack,
                member.links_tensor(x.device),
                member.config.std_floor_ratio,
                member.near_constant(),
                observation_only=member.observation_only,
                x=x,
            )
        return share.decisions.pop(layer.name)
