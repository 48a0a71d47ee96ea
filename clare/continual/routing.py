"""Autonomous routing (paper Alg. 2, Eq. 8) and the novelty score read off the same errors.

Per expandable layer: every discriminator scores the layer's input (Eq. 4), the one with the
smallest error wins, and the adapter it is linked to runs beside the frozen module (Eq. 3). Routing
is decided once per observation inside a routing session, so one chunk is integrated with one
consistent set of adapters.

Novelty (what ``RoutingReport`` returns per sample) answers "does any learned stage know this
input?", from two kinds of evidence, each read from the layers that see it alone:

- the frames: at each layer whose input is the observation alone (a camera's or the state's
  projection, ``observation_only``) and varied within its stages, the z-score of the best-fitting
  discriminator, ``min_j (e_j - mu_j) / sigma_j`` with sigma the effective standard deviation, is how
  many of that stage's own spreads the input lies above that stage's typical error; the median over
  those layers (the lower of the two middle values for an even count) combines them, so no single
  layer decides. Layers downstream of the instruction (the conditioning projection, the AdaLN
  modulations) mix it into their input, so a rewording moves their errors as well: counting them as
  well as the instruction would count the words twice. A configuration without such a layer reads
  every varying layer instead;
- the instruction: a layer whose input never varied within any stage (``near_constant``: the text
  projection sees one instruction per task) cannot use a spread, its std is about 0. What stage j's
  discriminator recorded of it is the stage's instruction itself (its ``input_mean``), so the evidence
  is the distance ``d`` of the input to that instruction, read against the stage the frames chose (the
  stage most varying layers routed to): ``z = novelty_z * d / instruction_distance``, where
  ``instruction_distance`` (``ClareConfig``) is how far an instruction must lie from the frames' own to
  be another instruction, not a rewording of it. A stage saved before input means were recorded uses
  its discriminator's error above its typical error instead, ``e - mu``, which approximates ``d``
  from below: an autoencoder that learned one point still partly reconstructs its neighbours.

The combined z is the larger of the two (either kind alone makes an input novel), and the score
``tanh(atanh(0.5) * z / novelty_z)`` for z > 0 and 0 otherwise: bounded in [0, 1], monotone in z, and
0.5 exactly where the input lies ``novelty_z`` effective standard deviations above the best stage's
typical error, or ``instruction_distance`` from the frames' stage's instruction: the threshold
``docs/continual.md`` documents (``clare.continual.novelty``). ``novelty_z`` and
``instruction_distance`` are part of the model's configuration, because how far a new task's frames
and words lie depends on the layers, the discriminators' size and the text encoder; each
configuration's values are chosen and measured on CW10 frames (docs/results/novelty/).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import torch
from torch import nn

from clare.continual.novelty import INSTRUCTION_DISTANCE, NOVELTY_Z
from clare.continual.stack import StackedDiscriminators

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
    stack: StackedDiscriminators | None = None  # whose statistics turn errors into z-scores
    std_floor_ratio: float = 0.0
    near_constant: bool = False  # the layer's input never varied within a stage
    observation_only: bool = False  # the layer reads the observation alone, not the instruction
    inputs: torch.Tensor | None = None  # a near-constant layer's input, for the instruction's distance

    def z_scores(self, absolute: bool = False) -> torch.Tensor | None:
        """(J, B) z-scores, computed when asked for: most calls (a robot's act) never read them."""
        if self.errors is None or self.stack is None:
            return None
        return self.stack.z_scores(self.errors, self.std_floor_ratio, absolute)

    def familiarity(self) -> torch.Tensor | None:
        """Per sample (B,), the signed z-score of the best-fitting discriminator."""
        z = self.z_scores()
        return None if z is None else z.min(0).values

    @classmethod
    def from_adapters(cls, adapter: torch.Tensor, **evidence: object) -> LayerDecision:
        if adapter.numel() == 1 or bool(adapter.min() == adapter.max()):
            return cls(adapter, int(adapter[0]), [], **evidence)  # type: ignore[arg-type]
        groups = [(int(k), (adapter == k).nonzero().squeeze(1)) for k in torch.unique(adapter).tolist()]
        return cls(adapter, None, groups, **evidence)  # type: ignore[arg-type]


def route(
    stack: StackedDiscriminators,
    links: torch.Tensor,
    x: torch.Tensor,
    std_floor_ratio: float,
    near_constant: bool = False,
    oracle_stages: torch.Tensor | None = None,
    observation_only: bool = False,
) -> LayerDecision:
    """Alg. 2 for one layer: errors of every discriminator (J, B), the argmin, its linked adapter.

    The errors come from one batched call whose argmin is certified to be the per-discriminator one
    (``StackedDiscriminators.routing_errors``). With ``oracle_stages`` (1-based, (B,)) each sample
    takes its own stage's link instead (diagnosis). ``near_constant`` and ``observation_only``
    describe the layer for novelty (``LayerDecision``).
    """
    errors = stack.routing_errors(x)
    return route_errors(
        errors, stack, links, std_floor_ratio, near_constant, oracle_stages, observation_only, x
    )


def route_errors(
    errors: torch.Tensor,
    stack: StackedDiscriminators,
    links: torch.Tensor,
    std_floor_ratio: float,
    near_constant: bool = False,
    oracle_stages: torch.Tensor | None = None,
    observation_only: bool = False,
    x: torch.Tensor | None = None,
) -> LayerDecision:
    """``route`` from the errors (J, B) of ``stack``'s discriminators on x, however they were computed;
    a near-constant layer keeps x for the instruction's distance."""
    chosen = errors.argmin(0)
    if oracle_stages is not None:
        stages = oracle_stages.to(errors.device)
        if stages.shape != (errors.shape[1],) or int(stages.min()) < 1 or int(stages.max()) > len(links):
            raise ValueError(f"oracle routing needs one stage in 1..{len(links)} per sample")
        adapter = links[stages - 1]
    else:
        adapter = links[chosen]
    return LayerDecision.from_adapters(
        adapter,
        discriminator=chosen,
        errors=errors,
        stack=stack,
        std_floor_ratio=std_floor_ratio,
        near_constant=near_constant,
        observation_only=observation_only,
        inputs=x if near_constant else None,
    )


def frames_z(decisions: list[LayerDecision]) -> torch.Tensor | None:
    """Per sample, the median of the best discriminator's z-score over the varying layers that read the
    observation alone (the module docstring), over every varying layer where none does, over every
    scored layer where none varies; None without evidence."""
    scored = [d for d in decisions if d.errors is not None]
    varying = [d for d in scored if not d.near_constant] or scored
    observed = [d for d in varying if d.observation_only] or varying
    z = [d.familiarity() for d in observed]
    if not z:
        return None
    return torch.stack(z).median(0).values if len(z) > 1 else z[0]


def instruction_z(
    decisions: list[LayerDecision], novelty_z: float, distance: float | None
) -> torch.Tensor | None:
    """Per sample, how far the instruction lies from the instruction of the stage the frames chose, in
    units where ``novelty_z`` is ``distance`` (the module docstring); None without an instruction layer,
    without a varying one, or without a distance. Where the chosen stage recorded no input mean, or the
    layer's input was not kept, the error above the stage's typical error stands in for the distance."""
    scored = [d for d in decisions if d.errors is not None and d.discriminator is not None]
    constant = [d for d in scored if d.near_constant]
    varying = [d for d in scored if not d.near_constant]
    if distance is None or not constant or not varying:
        return None
    chosen = torch.stack([d.discriminator for d in varying])  # (L, B) stage indices
    stage = chosen.mode(0).values if len(varying) > 1 else chosen[0]  # the frames' stage per sample
    z = [_instruction_away(layer, stage) * (novelty_z / distance) for layer in constant]
    return torch.stack(z).max(0).values


def _instruction_away(layer: LayerDecision, stage: torch.Tensor) -> torch.Tensor:
    """Per sample, how far a near-constant layer's input lies from the instruction of its stage ``stage``
    (B,): the exact distance to that stage's input mean, and where the stage recorded none (or the
    input was not kept) its discriminator's error above its typical error."""
    errors, stack = layer.errors, layer.stack
    if errors is None or stack is None:
        raise ValueError("an instruction's distance needs the layer's errors and discriminators")
    exact = None if layer.inputs is None else _anchor_distance(layer.inputs, stack, stage)
    if exact is not None and not bool(torch.isnan(exact).any()):
        return exact
    index = stage.to(errors.device)
    fallback = errors.gather(0, index[None])[0] - stack.error_mean.to(errors.device)[index]
    return fallback if exact is None else torch.where(torch.isnan(exact), fallback, exact)


def _anchor_distance(x: torch.Tensor, stack: StackedDiscriminators, stage: torch.Tensor) -> torch.Tensor:
    """Per sample, the distance of x (B, ..., D) to the input mean of its stage ``stage`` (B,), averaged
    over any token axes as the error is; NaN where that stage recorded no mean."""
    anchors = stack.input_means().to(x.device, x.dtype)[stage.to(x.device)]  # (B, D)
    anchors = anchors.view(x.shape[0], *([1] * (x.dim() - 2)), x.shape[-1])
    distance = torch.linalg.vector_norm(x - anchors, dim=-1)
    return distance.flatten(1).mean(-1) if distance.dim() > 1 else distance


def combined_z(
    decisions: list[LayerDecision],
    novelty_z: float = NOVELTY_Z,
    distance: float | None = INSTRUCTION_DISTANCE,
) -> torch.Tensor | None:
    """Per sample, the larger of the frames' z-score and the instruction's (either alone makes an input
    novel); the frames' alone without an instruction layer; None without evidence."""
    frames = frames_z(decisions)
    words = instruction_z(decisions, novelty_z, distance)
    if frames is None or words is None:
        return frames
    return torch.maximum(frames, words)


def novelty(
    decisions: list[LayerDecision],
    novelty_z: float = NOVELTY_Z,
    distance: float | None = INSTRUCTION_DISTANCE,
) -> torch.Tensor | None:
    """Per sample, the bounded novelty score described in the module docstring; None without evidence."""
    z = combined_z(decisions, novelty_z, distance)
    if z is None:
        return None
    return torch.tanh(z.clamp_min(0.0) * (math.atanh(0.5) / novelty_z))


@dataclass
class Session:
    """One routing session of one layer: the decision, and for a uniform one the adapter it runs."""

    decision: LayerDecision | None = None
    uniform: bool = False
    adapter: nn.Module | None = None
    share: SessionShare | None = None  # shared by the layers of one SharedInputGroup in this session


class SessionShare:
    """What one session's call of a ``SharedInputGroup`` left for the group's other layers: the input
    it scored and each layer's decision, each taken once (clare.continual.shared_routing)."""

    def __init__(self) -> None:
        self.input: torch.Tensor | None = None
        self.decisions: dict[str, LayerDecision] = {}


class RoutingState(threading.local):
    """A layer's routing mode and open session, per thread, so concurrent requests do not mix."""

    def __init__(self) -> None:
        self.forced: int | None = None
        self.oracle_stages: torch.Tensor | None = None
        self.session: Session | None = None
        self.capture: list[torch.Tensor] | None = None

    def __reduce__(self) -> tuple:
        return (RoutingState, ())
