"""Typed shapes of what the registry stores as JSON: a job's progress, a stage's record and its summary,
and the per-layer routing decision of an act response, so OpenAPI (and a client generated from it)
knows their fields.

Losses and statistics that are not finite (a phase without a loss, an old record) are null, never NaN.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field


def _finite_or_none(value: Any) -> Any:
    return None if isinstance(value, float) and not math.isfinite(value) else value


FiniteFloat = Annotated[float | None, BeforeValidator(_finite_or_none)]


class ProgressOut(BaseModel):
    """Where a stage or job is (service.registry.transitions.Progress); a phase without steps has 0
    of 0."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [{"phase": "adapters", "step": 400, "total": 2000, "loss": 0.31, "eta_s": 95.0}]
        }
    )

    phase: str | None = Field(
        default=None,
        description="A stage's: queued, loading, adapters, discriminators, saving, ready, failed, "
        "cancelled; a pre-training job's: queued, loading, pretrain, saving, done, failed; an "
        "evaluation's: queued, loading, rollouts, done, failed.",
    )
    step: int = 0
    total: int = 0
    loss: FiniteFloat = Field(default=None, description="Running loss of the phase; null where it has none.")
    eta_s: FiniteFloat = Field(default=None, description="Seconds left in the current phase.")


class LayerRecordOut(BaseModel):
    """One expandable layer's part of a stage (clare.continual.record.LayerRecord)."""

    model_config = ConfigDict(extra="allow")

    name: str
    z_scores: list[float] = Field(description="Eq. 6, one per discriminator that existed before the stage.")
    mean_errors: list[float]
    expanded: bool = Field(description="Whether the stage added an adapter here.")
    reason: str
    adapter: int = Field(description="The adapter the new discriminator links to (new if expanded).")
    discriminator: int = Field(description="Index of the new discriminator.")
    links: list[int] = Field(description="The layer's full link table after the stage.")
    adapter_parameters: int
    discriminator_parameters: int
    discriminator_loss: FiniteFloat
    error_mean: FiniteFloat
    error_std: FiniteFloat
    error_std_effective: FiniteFloat = None
    near_constant: bool = False
    prior_statistics: list[list[float]] = Field(default_factory=list)


class StageWarningOut(BaseModel):
    """Something about a stage an operator should look at (clare.continual.record.StageWarning)."""

    kind: str = Field(
        description="input_out_of_range: the stage's state lies far outside the base's pre-training data; "
        "error_spread: a layer's discriminator error spread exceeds its mean, so it separates nothing."
    )
    message: str
    layer: str | None = None
    dimension: int | None = Field(default=None, description="The state dimension, for input_out_of_range.")
    value: FiniteFloat = None


class LayerSummaryOut(BaseModel):
    """One expandable layer's part of a stage summary: its decision and its lowest z-scores, without the
    record's arrays over every earlier discriminator."""

    name: str
    expanded: bool = Field(description="Whether the stage added an adapter here.")
    adapter: int = Field(description="The adapter the new discriminator links to (new if expanded).")
    reason: str
    earlier: int = Field(
        description="How many discriminators existed before the stage: the record's z_scores."
    )
    lowest: list[tuple[int, float]] = Field(
        description="The lowest z-scores, lowest first, as [j, z]: z against the discriminator stage j "
        "added. A dozen at most, so a summary does not grow with the stage count."
    )


class RecordSummaryOut(BaseModel):
    """What a stage list shows of a ready stage's record (service.registry.stages.summarize): tasks,
    sizes, warnings and per layer the decision; a few kilobytes however many stages came before."""

    tasks: list[str]
    adapters_added: int | None = None
    warnings: list[StageWarningOut] = Field(
        default_factory=list, description="What an operator should look at; empty for a sound stage."
    )
    adapter_parameters: int = Field(description="The record's adapter_parameters, summed over its layers.")
    discriminator_parameters: int = Field(
        description="The record's discriminator_parameters, summed over its layers."
    )
    layers: list[LayerSummaryOut]


class StageRecordOut(BaseModel):
    """What a ready stage saw, decided and added (clare.continual.record.StageRecord.to_dict)."""

    model_config = ConfigDict(extra="allow")

    stage: int
    tasks: list[str]
    num_frames: int
    layers: list[LayerRecordOut]
    timings: dict[str, float] = Field(default_factory=dict, description="Seconds per phase.")
    adapter_loss: FiniteFloat = Field(default=None, description="Final flow-matching loss of the adapters.")
    z_score: str = Field(default="signed", description="absolute or signed: the form of z_scores.")
    adapters_added: int | None = None
    discriminators_added: int | None = None
    parameters_added: int | None = None
    warnings: list[StageWarningOut] = Field(
        default_factory=list, description="What an operator should look at; empty for a sound stage."
    )


class LayerRouting(BaseModel):
    """The routing decision at one expandable layer for one observation (Alg. 2)."""

    discriminator: int | None = Field(description="The discriminator with the lowest error; null for a base.")
    adapter: int | None = Field(description="The adapter it links to; null: the frozen layer alone.")
    errors: list[float] = Field(
        default_factory=list, description="Each discriminator's reconstruction error."
    )
