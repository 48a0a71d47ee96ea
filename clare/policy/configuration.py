"""The policy's configuration: feature schema, backbone sizes, encoders and sampling, with presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from clare.data.schema import FeatureSchema

ARCHITECTURES = ("dit_dec", "dit_encdec")
VISION_ENCODERS = ("cnn", "pretrained")
TEXT_ENCODERS = ("auto", "minilm", "hashed", "none")
# The file of a saved policy (``FlowMatchingPolicy.save_pretrained``) holding this configuration.
CONFIG_NAME = "config.json"


@dataclass
class PolicyConfig:
    """Everything needed to rebuild a FlowMatchingPolicy; stored as JSON beside its weights.

    ``text_encoder="auto"`` picks the MiniLM sentence encoder when it is installed and the hashed
    fallback otherwise; the policy records the concrete choice so a saved model reloads the same one.
    """

    schema: FeatureSchema
    preset_name: str = "custom"
    architecture: str = "dit_dec"
    dim: int = 128
    num_layers: int = 4
    num_heads: int = 4
    num_encoder_layers: int = 0
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    chunk_size: int = 16
    n_action_steps: int = 8
    num_inference_steps: int = 10
    vision_encoder: str = "cnn"
    vision_backbone_path: str | None = None
    cnn_channels: tuple[int, ...] = (32, 64, 128)
    vision_frozen: bool = False
    text_encoder: str = "auto"
    text_dim: int = 256
    std_floor: float = 1e-3

    def __post_init__(self) -> None:
        self.cnn_channels = tuple(int(c) for c in self.cnn_channels)
        problems = []
        if self.architecture not in ARCHITECTURES:
            problems.append(f"architecture must be one of {ARCHITECTURES}, got {self.architecture!r}")
        if self.vision_encoder not in VISION_ENCODERS:
            problems.append(f"vision_encoder must be one of {VISION_ENCODERS}, got {self.vision_encoder!r}")
        if self.vision_encoder == "pretrained" and not self.vision_backbone_path:
            problems.append("vision_encoder='pretrained' needs vision_backbone_path (a local directory)")
        if self.text_encoder not in TEXT_ENCODERS:
            problems.append(f"text_encoder must be one of {TEXT_ENCODERS}, got {self.text_encoder!r}")
        if self.dim <= 0 or self.num_heads <= 0 or self.dim % self.num_heads:
            problems.append(f"dim ({self.dim}) must be a positive multiple of num_heads ({self.num_heads})")
        if self.num_layers <= 0:
            problems.append(f"num_layers must be positive, got {self.num_layers}")
        if self.architecture == "dit_encdec" and self.num_encoder_layers <= 0:
            problems.append("architecture 'dit_encdec' needs num_encoder_layers > 0")
        if self.chunk_size <= 0 or not 0 < self.n_action_steps <= self.chunk_size:
            problems.append(
                f"need 0 < n_action_steps ({self.n_action_steps}) <= chunk_size ({self.chunk_size})"
            )
        if self.num_inference_steps <= 0:
            problems.append(f"num_inference_steps must be positive, got {self.num_inference_steps}")
        if problems:
            raise ValueError("invalid PolicyConfig: " + "; ".join(problems))

    @property
    def cameras(self) -> list[str]:
        return self.schema.camera_names

    @classmethod
    def preset(cls, name: str, schema: FeatureSchema, **overrides: Any) -> PolicyConfig:
        """``tiny`` (tests, one task in minutes on a CPU), ``small`` (CPU benchmark), ``paper`` (GPU)."""
        if name not in PRESETS:
            raise ValueError(f"unknown policy preset {name!r}; choose one of {sorted(PRESETS)}")
        values = {**PRESETS[name], **overrides}
        if values.get("architecture") == "dit_encdec" and "num_encoder_layers" not in overrides:
            values["num_encoder_layers"] = values["num_layers"]
        return cls(schema=schema, preset_name=name, **values)

    def replace(self, **changes: Any) -> PolicyConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        data["schema"] = self.schema.to_dict()
        data["cnn_channels"] = list(self.cnn_channels)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown PolicyConfig fields: {sorted(unknown)}")
        if "schema" not in data:
            raise ValueError("PolicyConfig data has no 'schema'")
        values = dict(data)
        values["schema"] = FeatureSchema.from_dict(data["schema"])
        return cls(**values)


PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"dim": 128, "num_layers": 4, "num_heads": 4, "cnn_channels": (16, 32, 64), "text_dim": 128},
    "small": {"dim": 256, "num_layers": 4, "num_heads": 8, "cnn_channels": (32, 64, 128), "text_dim": 256},
    "paper": {
        "dim": 512,
        "num_layers": 6,
        "num_heads": 16,
        "cnn_channels": (64, 128, 256, 256),
        "text_dim": 512,
    },
}
