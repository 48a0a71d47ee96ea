"""Episodes in memory: the form every file layout is read into and written from."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from clare.data.errors import DatasetError
from clare.data.schema import FeatureSchema


@dataclass
class Episode:
    """One demonstration: T frames of state, action and camera images, and its instruction."""

    task: str
    state: np.ndarray  # (T, state_dim) float32
    action: np.ndarray  # (T, action_dim) float32
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (T, H, W, 3) uint8

    @property
    def length(self) -> int:
        return int(self.state.shape[0])


@dataclass
class EpisodeDataset:
    """A set of episodes sharing one feature schema.

    ``ignored`` names each feature the file held that the schema does not use, with the reason: what
    an upload reports back, so nothing is dropped silently.
    """

    schema: FeatureSchema
    episodes: list[Episode]
    fps: int = 20
    ignored: dict[str, str] = field(default_factory=dict)

    @property
    def tasks(self) -> list[str]:
        return sorted({episode.task for episode in self.episodes})

    @property
    def num_frames(self) -> int:
        return sum(episode.length for episode in self.episodes)

    def validate(self, max_episode_length: int = 100_000) -> None:
        """Check every episode against the schema; raise DatasetError naming the first problem."""
        if not self.episodes:
            raise DatasetError("empty", "the dataset has no episodes")
        specs = self.schema.features()
        for index, episode in enumerate(self.episodes):
            where = f"episode {index}"
            if not isinstance(episode.task, str) or not episode.task.strip():
                raise DatasetError("schema_mismatch", f"{where} has no task instruction")
            length = episode.length
            if length == 0:
                raise DatasetError("empty", f"{where} has no frames")
            if length > max_episode_length:
                raise DatasetError("too_large", f"{where} has {length} frames (limit {max_episode_length})")
            arrays = {"observation.state": episode.state, "action": episode.action}
            arrays.update({self.schema.image_key(cam): img for cam, img in episode.images.items()})
            unexpected = set(arrays) - set(specs)
            if unexpected:
                raise DatasetError(
                    "schema_mismatch", f"{where} has features not in the schema: {sorted(unexpected)}"
                )
            for name, spec in specs.items():
                if name not in arrays:
                    raise DatasetError("schema_mismatch", f"{where} is missing feature {name!r}")
                array = np.asarray(arrays[name])
                expected = (length, *spec.shape)
                if array.shape != expected:
                    raise DatasetError(
                        "schema_mismatch", f"{where}: {name} has shape {array.shape}, expected {expected}"
                    )
                if array.dtype != np.dtype(spec.dtype):
                    raise DatasetError(
                        "schema_mismatch", f"{where}: {name} has dtype {array.dtype}, expected {spec.dtype}"
                    )
                if spec.dtype != "uint8" and not np.isfinite(array).all():
                    raise DatasetError("non_finite", f"{where}: {name} contains NaN or inf")
