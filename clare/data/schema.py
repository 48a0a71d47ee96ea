"""The feature schema: which observations and actions a policy consumes, with LeRobot's names."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

STATE = "observation.state"
ACTION = "action"
TASK = "task"
IMAGE_PREFIX = "observation.images."


@dataclass(frozen=True)
class FeatureSpec:
    """One array feature per frame: its LeRobot name, per-frame shape and dtype."""

    name: str
    shape: tuple[int, ...]
    dtype: str


@dataclass(frozen=True)
class FeatureSchema:
    """What one frame holds: a proprioceptive state, an action, and any number of RGB cameras.

    Cameras map a name (the ``<cam>`` of ``observation.images.<cam>``) to (height, width).
    """

    state_dim: int
    action_dim: int
    cameras: dict[str, tuple[int, int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.state_dim <= 0 or self.action_dim <= 0:
            raise ValueError("state_dim and action_dim must be positive")
        for cam, size in self.cameras.items():
            if len(size) != 2 or min(size) <= 0:
                raise ValueError(f"camera {cam!r} needs a positive (height, width), got {size}")

    @property
    def camera_names(self) -> list[str]:
        return sorted(self.cameras)

    def image_key(self, camera: str) -> str:
        return f"{IMAGE_PREFIX}{camera}"

    def features(self) -> dict[str, FeatureSpec]:
        """Every array feature by its LeRobot name, cameras in sorted order."""
        specs = {STATE: FeatureSpec(STATE, (self.state_dim,), "float32")}
        for cam in self.camera_names:
            h, w = self.cameras[cam]
            key = self.image_key(cam)
            specs[key] = FeatureSpec(key, (h, w, 3), "uint8")
        specs[ACTION] = FeatureSpec(ACTION, (self.action_dim,), "float32")
        return specs

    def to_dict(self) -> dict[str, Any]:
        return {
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "cameras": {cam: list(size) for cam, size in sorted(self.cameras.items())},
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeatureSchema:
        cameras = {str(cam): (int(size[0]), int(size[1])) for cam, size in data.get("cameras", {}).items()}
        return cls(state_dim=int(data["state_dim"]), action_dim=int(data["action_dim"]), cameras=cameras)
