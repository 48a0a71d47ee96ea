"""The stage record: plain data about what one stage saw, decided and added, for the registry."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


@dataclass
class LayerRecord:
    """One expandable layer's part of a stage."""

    name: str
    z_scores: list[float]  # Eq. 6, one per discriminator that existed before the stage
    mean_errors: list[float]
    expanded: bool
    reason: str
    adapter: int  # the adapter the new discriminator links to (new if expanded)
    discriminator: int  # index of the new discriminator
    links: list[int]  # the layer's full link table after the stage
    adapter_parameters: int
    discriminator_parameters: int
    discriminator_loss: float
    error_mean: float  # the new discriminator's error statistics on its stage's features
    error_std: float
    error_std_effective: float | None = None  # what z-scores divide by (std floored at a share of the mean)
    near_constant: bool = False  # the stage's input to this layer did not vary (e.g. one instruction)
    # (mean, std) of the discriminators that existed before the stage: the statistics behind z_scores
    prior_statistics: list[list[float]] = field(default_factory=list)

    def evidence(self) -> list[tuple[int, float, float]]:
        """(stage, z-score, mean error) of every discriminator that existed before the stage, in order:
        the discriminator of stage j said z_scores[j - 1] about this stage's data."""
        return [
            (stage, z, error)
            for stage, (z, error) in enumerate(zip(self.z_scores, self.mean_errors, strict=True), 1)
        ]


# A stage's state more than this many of the base's pre-training standard deviations from the
# pre-training mean lies outside what the base was trained on: the stage is flagged.
INPUT_RANGE_BOUND = 10.0


@dataclass
class StageWarning:
    """Something about a stage an operator should look at; ``kind`` is stable, ``message`` says what."""

    kind: str  # "input_out_of_range" or "error_spread"
    message: str
    layer: str | None = None
    dimension: int | None = None
    value: float | None = None


@dataclass
class StageRecord:
    """Stage ``stage`` (1-based): its tasks, per-layer evidence and decisions, sizes and timings."""

    stage: int
    tasks: list[str]
    num_frames: int
    layers: list[LayerRecord]
    timings: dict[str, float] = field(default_factory=dict)  # seconds per phase
    adapter_loss: float = float("nan")  # final flow-matching loss (mean of the last steps)
    z_score: str = (
        "signed"  # the form of z_scores: "absolute" |e - mean| / std or "signed"; older records are signed
    )
    warnings: list[StageWarning] = field(default_factory=list)

    @property
    def adapters_added(self) -> int:
        return sum(layer.expanded for layer in self.layers)

    @property
    def parameters_added(self) -> int:
        return sum(layer.adapter_parameters + layer.discriminator_parameters for layer in self.layers)

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["adapters_added"] = self.adapters_added
        data["discriminators_added"] = len(self.layers)
        data["parameters_added"] = self.parameters_added
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StageRecord:
        fields = {f.name for f in dataclasses.fields(cls)}
        missing = fields - set(data) - {"timings", "adapter_loss", "z_score", "warnings"}
        if missing:
            raise ValueError(f"stage record is missing {sorted(missing)}")
        values = {key: data[key] for key in fields if key in data}
        values["layers"] = [LayerRecord(**layer) for layer in data["layers"]]
        values["warnings"] = [StageWarning(**warning) for warning in data.get("warnings", [])]
        return cls(**values)


def stage_warnings(layers: list[LayerRecord], normalized_extent: list[float]) -> list[StageWarning]:
    """The warnings of a stage: state dimensions that reach beyond INPUT_RANGE_BOUND pre-training
    standard deviations (``normalized_extent``: per dimension, the largest |normalised value| of the
    stage's frames), and layers whose new discriminator's error spread exceeds its mean (it then
    separates nothing: routing and novelty read noise there)."""
    warnings = [
        StageWarning(
            "input_out_of_range",
            f"state dimension {dim} reaches {extent:.3g} pre-training standard deviations from the "
            f"base's mean (bound {INPUT_RANGE_BOUND:g}): the base never saw such inputs",
            dimension=dim,
            value=float(extent),
        )
        for dim, extent in enumerate(normalized_extent)
        if extent > INPUT_RANGE_BOUND
    ]
    warnings += [
        StageWarning(
            "error_spread",
            f"layer {layer.name}: the discriminator's error std {layer.error_std:.3g} exceeds its mean "
            f"{layer.error_mean:.3g}, so it cannot tell this stage's inputs from others",
            layer=layer.name,
            value=float(layer.error_std / layer.error_mean) if layer.error_mean > 0 else None,
        )
        for layer in layers
        if layer.error_std > layer.error_mean
    ]
    return warnings
