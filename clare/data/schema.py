"""The feature schema: which observations and actions a policy consumes, with LeRobot's names.

A policy's state vector may be built from several ``observation.*`` keys of a dataset (LeRobot splits
proprioception, ``observation.state``, from e.g. ``observation.environment_state``): ``state_keys``
names them, in order, with their sizes; the episodes and the policy batch hold their concatenation as
``observation.state``. The default is ``observation.state`` alone, and a schema with the default says
nothing about it in ``to_dict``, so older records and hashes stay as they were.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

STATE = "observation.state"
ACTION = "action"
TASK = "task"
IMAGE_PREFIX = "observation.images."
OBSERVATION_PREFIX = "observation."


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
    ``state_keys`` lists the (key, size) pairs whose concatenation is the state, empty for
    ``observation.state`` alone; the sizes add up to ``state_dim``.
    """

    state_dim: int
    action_dim: int
    cameras: dict[str, tuple[int, int]] = field(default_factory=dict)
    state_keys: tuple[tuple[str, int], ...] = ()

    def __post_init__(self) -> None:
        if self.state_dim <= 0 or self.action_dim <= 0:
            raise ValueError("state_dim and action_dim must be positive")
        for cam, size in self.cameras.items():
            if len(size) != 2 or min(size) <= 0:
                raise ValueError(f"camera {cam!r} needs a positive (height, width), got {size}")
        keys = tuple((str(key), int(dim)) for key, dim in self.state_keys) or ((STATE, self.state_dim),)
        names = [key for key, _ in keys]
        if len(set(names)) != len(names):
            raise ValueError(f"state_keys repeat a key: {names}")
        for key, dim in keys:
            if not key.startswith(OBSERVATION_PREFIX) or key.startswith(IMAGE_PREFIX) or dim <= 0:
                raise ValueError(
                    f"state key {key!r} must be an observation.* vector (not a camera) of positive size"
                )
        if sum(dim for _, dim in keys) != self.state_dim:
            raise ValueError(
                f"state_keys {list(keys)} add up to {sum(d for _, d in keys)}, not {self.state_dim}"
            )
        object.__setattr__(self, "state_keys", keys)

    @property
    def state_key_names(self) -> list[str]:
        """The ``observation.*`` keys whose values, in this order, make the state vector."""
        return [key for key, _ in self.state_keys]

    @property
    def default_state(self) -> bool:
        """True when the state is ``observation.state`` alone."""
        return self.state_keys == ((STATE, self.state_dim),)

    @property
    def joined(self) -> FeatureSchema:
        """The same features with the state as ``observation.state`` alone: what the policy batch
        holds (the concatenation of the state keys), and what a simulator's state vector is."""
        return FeatureSchema(self.state_dim, self.action_dim, dict(self.cameras))

    def describe_state(self) -> str:
        """How the state adds up: ``observation.state (4) + observation.environment_state (35) = 39``,
        or ``observation.state (39)`` for the default."""
        if self.default_state:
            return f"{STATE} ({self.state_dim})"
        parts = " + ".join(f"{key} ({dim})" for key, dim in self.state_keys)
        return f"{parts} = {self.state_dim}"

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
        data: dict[str, Any] = {
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "cameras": {cam: list(size) for cam, size in sorted(self.cameras.items())},
        }
        if not self.default_state:
            data["state_keys"] = [[key, dim] for key, dim in self.state_keys]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeatureSchema:
        cameras = {str(cam): (int(size[0]), int(size[1])) for cam, size in data.get("cameras", {}).items()}
        keys = tuple((str(key), int(dim)) for key, dim in data.get("state_keys") or ())
        return cls(
            state_dim=int(data["state_dim"]),
            action_dim=int(data["action_dim"]),
            cameras=cameras,
            state_keys=keys,
        )
