"""Dynamic expansion (paper Algorithm 1, Eq. 7) as a pure decision on z-scores and mean errors."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class LayerEvidence:
    """What the existing discriminators of one layer say about the new stage's data."""

    z_scores: Sequence[float]  # Eq. 6, one per existing discriminator
    mean_errors: Sequence[float]  # mean reconstruction error, one per existing discriminator
    links: Sequence[int]  # adapter each existing discriminator is linked to
    num_adapters: int
    near_constant: bool = False  # the new stage's input to this layer does not vary (one instruction)


@dataclass(frozen=True)
class LayerDecisionPlan:
    """The new discriminator of a layer links to ``link``; ``expand`` says whether that is a new adapter."""

    expand: bool
    link: int
    reason: str


def plan_expansion(
    stage: int, evidence: dict[str, LayerEvidence], gamma: float
) -> dict[str, LayerDecisionPlan]:
    """Per layer (in ``evidence`` order, shallow to deep): new adapter or auxiliary discriminator.

    Stage 1 expands every layer. Later, a layer expands only if every z-score exceeds gamma;
    otherwise its new discriminator links to the adapter of the discriminator with the lowest mean
    error (Eq. 7). If no layer expands, the shallowest one does and its new discriminator links to
    the new adapter, so every stage adds some parameters; a layer whose input is constant within the
    stage is passed over for that (its adapter could only add a constant bias), unless all are.
    """
    if not evidence:
        raise ValueError("expansion needs at least one expandable layer")
    plans: dict[str, LayerDecisionPlan] = {}
    for name, ev in evidence.items():
        if not (len(ev.z_scores) == len(ev.mean_errors) == len(ev.links)):
            raise ValueError(f"layer {name!r}: z_scores, mean_errors and links differ in length")
        if stage == 1 or not ev.z_scores:
            plans[name] = LayerDecisionPlan(True, ev.num_adapters, "first stage")
        elif all(z > gamma for z in ev.z_scores):
            plans[name] = LayerDecisionPlan(True, ev.num_adapters, f"all z-scores > gamma={gamma}")
        else:
            nearest = min(range(len(ev.mean_errors)), key=lambda j: ev.mean_errors[j])
            plans[name] = LayerDecisionPlan(False, ev.links[nearest], f"auxiliary: discriminator {nearest}")
    if not any(plan.expand for plan in plans.values()):
        varying = [name for name, ev in evidence.items() if not ev.near_constant]
        shallowest = (varying or list(evidence))[0]
        reason = (
            "shallowest: nothing expanded"
            if shallowest == next(iter(evidence))
            else ("shallowest with a varying input: nothing expanded")
        )
        plans[shallowest] = LayerDecisionPlan(True, evidence[shallowest].num_adapters, reason)
    return plans
