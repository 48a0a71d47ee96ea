"""Policies: a base checkpoint, its feature schema and configuration, and how far it has learned."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from service.schemas.common import SEED_MAX, UtcDatetime

NAME_PATTERN = r"^[a-z0-9][a-z0-9._-]{0,127}$"


class FeatureSchemaIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    state_dim: int = Field(gt=0, le=4096)
    action_dim: int = Field(gt=0, le=1024)
    cameras: dict[str, tuple[int, int]] = Field(
        default_factory=dict, description="Camera name -> (height, width) of its RGB images."
    )
    state_keys: list[tuple[str, int]] = Field(
        default_factory=list,
        max_length=64,
        description="The observation.* keys whose values, concatenated in this order, form the state "
        "vector, each with its size (they add up to state_dim); empty: observation.state alone. "
        'Example: [["observation.state", 4], ["observation.environment_state", 35]].',
    )


class PolicyCreate(BaseModel):
    """A new policy with a freshly initialised base model built from a preset of clare.policy."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "name": "arm-1",
                    "description": "bench arm, wrist camera",
                    "feature_schema": {"state_dim": 39, "action_dim": 4, "cameras": {"wrist": [64, 64]}},
                    "preset": "tiny",
                    "overrides": {"chunk_size": 16},
                    "clare_preset": "small",
                    "clare_overrides": {"gamma": 1.0},
                    "seed": 0,
                }
            ]
        },
    )

    name: str = Field(pattern=NAME_PATTERN, description="URL-safe, unique.")
    description: str = Field(default="", max_length=2000)
    feature_schema: FeatureSchemaIn
    preset: Literal["tiny", "small", "paper"] = "tiny"
    overrides: dict[str, Any] = Field(default_factory=dict, description="PolicyConfig fields to change.")
    clare_preset: Literal["small", "paper"] = "small"
    clare_overrides: dict[str, Any] = Field(default_factory=dict, description="ClareConfig fields to change.")
    seed: int = Field(default=0, ge=0, le=SEED_MAX, description="Seed of the base model's initialisation.")


class PolicyOut(BaseModel):
    model_config = ConfigDict(
        from_attributes=True,
        json_schema_extra={
            "examples": [
                {
                    "id": 1,
                    "name": "arm-1",
                    "description": "",
                    "feature_schema": {"state_dim": 39, "action_dim": 4, "cameras": {}},
                    "policy_config": {"policy": {"preset_name": "tiny", "dim": 128}, "clare": {"gamma": 1.0}},
                    "base_artifact": "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08",
                    "current_version": 2,
                    "created_at": "2026-12-12T06:00:00Z",
                }
            ]
        },
    )

    id: int
    name: str
    description: str
    feature_schema: dict[str, Any] = Field(
        description="state_dim, action_dim, cameras and, when the state is built from several keys, "
        "state_keys (as in FeatureSchemaIn)."
    )
    policy_config: dict[str, Any] = Field(description="{'policy': PolicyConfig, 'clare': ClareConfig}")
    base_artifact: str
    current_version: int = Field(description="Newest ready stage; 0 means only the base checkpoint.")
    created_at: UtcDatetime


class OpenpiMappingIn(BaseModel):
    """How an openpi robot client's observation keys map onto the policy's features: entries added to
    (or replacing) the default mapping, and the key that holds the instruction."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "features": {
                        "observation/exterior_image_1_left": "observation.images.front",
                        "observation/joint_position": "observation.state",
                    },
                    "prompt": "prompt",
                }
            ]
        },
    )

    features: dict[str, str] = Field(
        default_factory=dict, max_length=64, description="openpi key -> the policy's feature key."
    )
    prompt: str = Field(default="prompt", min_length=1, max_length=200, description="The instruction's key.")


class OpenpiMappingOut(BaseModel):
    """The mapping the openpi endpoint applies (the default with the stored entries on top), and what
    is stored (null: the default alone)."""

    features: dict[str, str]
    prompt: str
    stored: OpenpiMappingIn | None
