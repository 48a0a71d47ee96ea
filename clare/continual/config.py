"""CLARE's hyper-parameters: where it grows (target modules), what grows (adapters, discriminators),
when (gamma) and how it is trained."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from clare.continual.novelty import INSTRUCTION_DISTANCE, NOVELTY_Z

_FEATURES = (r"proj_images\.[^.]+", "proj_text", "proj_state")
# The layers whose input is the observation alone (a camera's or the state's projection): what novelty
# reads as the frames' evidence, apart from the instruction (clare.continual.routing).
_OBSERVATION = (r"proj_images\.[^.]+", "proj_state")
_PROJECTIONS = (*_FEATURES, "proj_cond")
# The layers whose input carries the instruction: its own projection and the conditioning projection
# (which reads every feature's token, as the paper's linear projection reads its VLM's fused tokens).
_INSTRUCTED = ("proj_text", "proj_cond")
_ADALN = (r"decoder\.blocks\.\d+\.adaln",)
_DECODER = (r"decoder\.blocks\.\d+\.ffn\.fc[12]",)
_ENCODER = (r"encoder\.layers\.\d+\.ffn\.fc[12]",)
# The named placements of ``layer_kind``: the target modules (module paths of the base, each a regular
# expression matched against the whole path, as PEFT's ``target_modules``) that get adapters, shallow
# to deep.
PLACEMENTS: dict[str, tuple[str, ...]] = {
    # the conditioning projection: the paper's simulation setup and the reference implementation's
    # released configurations
    "cond": ("proj_cond",),
    # each camera's, the text's and the state's projection
    "features": _FEATURES,
    "projections": _PROJECTIONS,
    # and every decoder block's AdaLN modulation: the paper's hardware setup
    "projections_adaln": (*_PROJECTIONS, *_ADALN),
    # the old name of projections_adaln, kept so models saved under it load
    "default": (*_PROJECTIONS, *_ADALN),
    # the instructed projections and every AdaLN modulation: no layer that reads the observation alone.
    # Such a layer cannot tell tasks of one scene apart (twins), and its choice feeds every later
    # layer's input, so one wrong choice there routes the whole model to the twin's stage
    # (docs/results/README.md, the twins section)
    "instructed_adaln": (*_INSTRUCTED, *_ADALN),
    "adaln": _ADALN,
    # the decoder's feed-forward Linears
    "decoder": _DECODER,
    # DiT-EncDec's encoder feed-forward blocks (and the decoder's)
    "encoder": _ENCODER,
    "encoder_decoder": (*_ENCODER, *_DECODER),
}
# What a base may lack: cameras, a text encoder.
OPTIONAL_TARGETS = frozenset(_FEATURES[:2])
ADAPTER_TYPES = ("mlp", "lora")
Z_SCORE_FORMS = ("absolute", "signed")
STRUCTURAL_FIELDS = (
    "layer_kind",
    "target_modules",
    "adapter",
    "adapter_width",
    "adapter_widths",
    "lora_alpha",
    "discriminator_hidden",
    "discriminator_hiddens",
    "discriminator_bottleneck",
)
# Fields that fix how a model's statistics are read: every stage of one model must agree on them too.
SCORING_FIELDS = ("z_score", "std_floor_ratio", "novelty_z", "instruction_distance")
# Fields of earlier versions that no longer mean anything; stored configurations that carry them load.
RETIRED_FIELDS = ("ema_momentum",)
# What a stored configuration that lacks a field meant when it was written (not today's default).
LEGACY_VALUES = {"discriminator_bottleneck": "relu"}
BOTTLENECKS = ("linear", "relu")


@dataclass
class ClareConfig:
    """Settings of one continual-learning run, stored with the base checkpoint.

    The defaults are small enough for a CPU; ``ClareConfig.preset("paper")`` gives the paper's sizes
    (Table I, simulation column, and the reference implementation's module shapes).
    """

    # Where adapters go: a named placement of PLACEMENTS, or, when ``target_modules`` is given, those
    # module paths (regular expressions over the whole path, each of which must match a Linear).
    layer_kind: str = "cond"
    target_modules: tuple[str, ...] = ()
    adapter: str = "mlp"
    adapter_width: int = 64
    # Per-layer widths by module-path prefix (the longest matching prefix wins), e.g. {"proj_cond": 128}.
    adapter_widths: dict[str, int] = dataclasses.field(default_factory=dict)
    lora_alpha: float = 16.0
    discriminator_hidden: tuple[int, ...] = (32, 8, 32)
    # Per-layer discriminator sizes by module-path prefix (the longest matching prefix wins).
    discriminator_hiddens: dict[str, tuple[int, ...]] = dataclasses.field(default_factory=dict)
    # the autoencoders' narrowest layer: linear (a ReLU there can switch a unit off for good) or relu
    discriminator_bottleneck: str = "linear"
    gamma: float = 2.5
    # Eq. 6 over |e - mean| / std (the reference implementation; gamma = 0 then expands every layer)
    # or over the signed (e - mean) / std.
    z_score: str = "absolute"
    # The standard deviation a z-score divides by is at least this fraction of the mean error
    # (docs/continual.md: why, and why 0.5).
    std_floor_ratio: float = 0.5
    # The combined z-score at which an act's novelty is 0.5, the documented threshold. How far a new
    # task's frames lie from every learned stage, in z, depends on the layers and the discriminators'
    # size, so each configuration is calibrated on CW10 frames (docs/results/novelty/).
    novelty_z: float = NOVELTY_Z
    # How far an instruction must lie from the instruction of the stage the frames chose (in the text
    # projection's input space) to count as another instruction, not a rewording: novelty is 0.5
    # there. None leaves the instruction out of the score (clare.continual.routing).
    instruction_distance: float | None = INSTRUCTION_DISTANCE
    adapter_steps: int = 300
    adapter_lr: float = 1e-3
    adapter_batch: int = 32
    grad_clip: float = 1.0  # max gradient norm in adapter training, as in every baseline (0: off)
    discriminator_steps: int = 300
    discriminator_lr: float = 2e-3
    discriminator_batch: int = 64
    max_feature_frames: int = 4096
    feature_batch: int = 256
    seed: int = 0

    def __post_init__(self) -> None:
        self.discriminator_hidden = tuple(int(h) for h in self.discriminator_hidden)
        self.target_modules = tuple(str(pattern) for pattern in self.target_modules)
        self.adapter_widths = {str(k): int(v) for k, v in dict(self.adapter_widths).items()}
        self.discriminator_hiddens = {
            str(k): tuple(int(h) for h in v) for k, v in dict(self.discriminator_hiddens).items()
        }
        problems = []
        if self.layer_kind not in PLACEMENTS:
            problems.append(f"layer_kind must be one of {sorted(PLACEMENTS)}, got {self.layer_kind!r}")
        for pattern in self.target_modules:
            try:
                re.compile(pattern)
            except re.error as error:
                problems.append(f"target_modules: {pattern!r} is not a regular expression ({error})")
        if self.adapter not in ADAPTER_TYPES:
            problems.append(f"adapter must be one of {ADAPTER_TYPES}, got {self.adapter!r}")
        positive = (
            "adapter_width",
            "adapter_steps",
            "adapter_batch",
            "discriminator_steps",
            "discriminator_batch",
            "max_feature_frames",
            "feature_batch",
        )
        problems += [
            f"{name} must be positive, got {getattr(self, name)}"
            for name in positive
            if getattr(self, name) <= 0
        ]
        problems += [
            f"{name} must be a positive finite number, got {getattr(self, name)}"
            for name in ("adapter_lr", "discriminator_lr", "lora_alpha", "novelty_z")
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0)
        ]
        if not self.discriminator_hidden or min(self.discriminator_hidden) <= 0:
            problems.append(f"discriminator_hidden needs positive sizes, got {self.discriminator_hidden}")
        problems += [
            f"discriminator_hiddens[{prefix!r}] needs positive sizes, got {list(sizes)}"
            for prefix, sizes in self.discriminator_hiddens.items()
            if not sizes or min(sizes) <= 0
        ]
        if not (math.isfinite(self.grad_clip) and self.grad_clip >= 0):
            problems.append(f"grad_clip must be a finite number >= 0, got {self.grad_clip}")
        if not math.isfinite(self.gamma):
            problems.append(f"gamma must be finite, got {self.gamma}")
        if self.discriminator_bottleneck not in BOTTLENECKS:
            problems.append(
                f"discriminator_bottleneck must be one of {BOTTLENECKS}, "
                f"got {self.discriminator_bottleneck!r}"
            )
        if self.z_score not in Z_SCORE_FORMS:
            problems.append(f"z_score must be one of {Z_SCORE_FORMS}, got {self.z_score!r}")
        if self.instruction_distance is not None and not (
            math.isfinite(self.instruction_distance) and self.instruction_distance > 0
        ):
            problems.append(
                f"instruction_distance must be None or positive and finite, got {self.instruction_distance}"
            )
        if not (math.isfinite(self.std_floor_ratio) and self.std_floor_ratio >= 0):
            problems.append(f"std_floor_ratio must be a finite number >= 0, got {self.std_floor_ratio}")
        problems += [
            f"adapter_widths[{prefix!r}] must be positive, got {width}"
            for prefix, width in self.adapter_widths.items()
            if width <= 0
        ]
        if problems:
            raise ValueError("invalid ClareConfig: " + "; ".join(problems))

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> ClareConfig:
        """``small`` (the CPU defaults) or ``paper`` (1024-wide adapters, D-256-128-256-D discriminators)."""
        if name not in PRESETS:
            raise ValueError(f"unknown CLARE preset {name!r}; choose one of {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    def structure(self) -> dict[str, Any]:
        """The fields that fix module shapes and how statistics are read; all stages of one model
        and its checkpoints must agree on them."""
        return {name: getattr(self, name) for name in STRUCTURAL_FIELDS + SCORING_FIELDS}

    def targets(self, paths: Iterable[str]) -> list[str]:
        """The module paths of ``paths`` (a base's, in its order) that get adapters: those that match
        ``target_modules``, or ``layer_kind``'s placement. ValueError when a pattern matches nothing
        (a typo must not shrink the model), but for a camera's or the text's projection, which a
        named placement names whether or not the base has them."""
        paths = list(paths)
        patterns = self.target_modules or PLACEMENTS[self.layer_kind]
        compiled = [re.compile(pattern) for pattern in patterns]
        unmatched = [p for p, c in zip(patterns, compiled, strict=True) if not any(map(c.fullmatch, paths))]
        if not self.target_modules:
            unmatched = [pattern for pattern in unmatched if pattern not in OPTIONAL_TARGETS]
        if unmatched:
            named = "target_modules" if self.target_modules else f"layer_kind {self.layer_kind!r}"
            raise ValueError(f"{named}: {unmatched} match no module of the base")
        return [path for path in paths if any(c.fullmatch(path) for c in compiled)]

    def width_for(self, layer: str) -> int:
        """The adapter width of module path ``layer``: the longest matching ``adapter_widths`` prefix."""
        return _by_prefix(self.adapter_widths, layer, self.adapter_width)

    def hidden_for(self, layer: str) -> tuple[int, ...]:
        """The discriminator sizes of ``layer``: the longest matching ``discriminator_hiddens`` prefix."""
        return _by_prefix(self.discriminator_hiddens, layer, self.discriminator_hidden)

    def replace(self, **changes: Any) -> ClareConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["discriminator_hidden"] = list(self.discriminator_hidden)
        data["target_modules"] = list(self.target_modules)
        data["adapter_widths"] = dict(self.adapter_widths)
        data["discriminator_hiddens"] = {k: list(v) for k, v in self.discriminator_hiddens.items()}
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ClareConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known - set(RETIRED_FIELDS)
        if unknown:
            raise ValueError(f"unknown ClareConfig fields: {sorted(unknown)}")
        return cls(**{**LEGACY_VALUES, **{k: v for k, v in data.items() if k in known}})


def _by_prefix(table: dict[str, Any], layer: str, default: Any) -> Any:
    matches = [prefix for prefix in table if layer.startswith(prefix)]
    return table[max(matches, key=len)] if matches else default


# The default: every layer whose input carries the instruction (the text's and the conditioning
# projection) and every AdaLN modulation, sized to keep a stage within 3% of the small base: a 32-wide
# conditioning adapter, a 4-wide text one (its input is one instruction per stage), 8-wide AdaLN ones,
# and small discriminators. The layer-placement ablation (docs/results/ablation_cw5/) chose the per-
# feature projections and AdaLN (FWT 88.0 on CW5; this one 86.0); the twins benchmark then showed the
# state's projection routing whole episodes to a same-scene twin's stage: it reads the observation
# alone, so its choice between twins is arbitrary, and it feeds every later layer (docs/results/
# README.md, the twins section).
# Novelty is 0.5 at a combined z of 3 (``novelty_z``): the smallest z of the calibration grid that flags
# at most 1% of learned tasks' frames and 2% of reworded ones, on CW10 frames of another seed than the
# one it is measured on (docs/results/novelty/).
SMALL_DEFAULT: dict[str, Any] = {
    "layer_kind": "instructed_adaln",
    # what every benchmark of docs/results trains a stage with (CW10, twins): 2,000 adapter steps at
    # batch 32 and 2,000 discriminator steps, so a stage taught through the service is the one measured
    "adapter_steps": 2000,
    "discriminator_steps": 2000,
    "novelty_z": 3.0,
    # an instruction 0.87 away from the frames' stage's (all-MiniLM-L6-v2's unit vectors: cosine 0.62)
    # is another task's: the largest distance that flags 90% of other tasks' instructions, chosen on
    # the seven CW10 tasks the novelty check does not teach, whose rewordings lie 0.13-0.64 from their
    # own (docs/results/novelty/calibrate_instruction_distance.py)
    "instruction_distance": 0.87,
    "adapter_widths": {"proj_cond": 32, "proj_text": 4, "decoder": 8},
    "discriminator_hiddens": {
        "proj_cond": (16, 4, 16),
        "proj_text": (8, 2, 8),
        "decoder": (8, 2, 8),
    },
}

PRESETS: dict[str, dict[str, Any]] = {
    "small": SMALL_DEFAULT,
    "paper": {
        "adapter_width": 1024,
        "discriminator_hidden": (256, 128, 256),
        "gamma": 2.5,
        "adapter_steps": 20_000,
        "adapter_lr": 1e-4,
        "adapter_batch": 32,
        "discriminator_steps": 2_000,
        "discriminator_lr": 5e-4,
        "discriminator_batch": 32,
        "max_feature_frames": 50_000,
    },
}


def reads_observation_only(layer: str) -> bool:
    """Whether the base module at path ``layer`` reads the observation alone, not the instruction."""
    return any(re.fullmatch(pattern, layer) for pattern in _OBSERVATION)
