"""Random demonstration datasets of any schema, for tests that need data of a given shape."""

from __future__ import annotations

import numpy as np

from clare.data import Episode, EpisodeDataset, FeatureSchema


def random_dataset(
    schema: FeatureSchema,
    lengths: tuple[int, ...],
    *,
    seed: int = 0,
    task: str = "task {}",
    fps: int = 15,
) -> EpisodeDataset:
    """Episodes of the given lengths with random values; ``task`` alternates between two instructions."""
    rng = np.random.default_rng(seed)
    episodes = [
        Episode(
            task=task.format(i % 2),
            state=rng.normal(size=(n, schema.state_dim)).astype(np.float32),
            action=rng.normal(size=(n, schema.action_dim)).astype(np.float32),
            images={
                cam: rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
                for cam, (h, w) in schema.cameras.items()
            },
        )
        for i, n in enumerate(lengths)
    ]
    return EpisodeDataset(schema=schema, episodes=episodes, fps=fps)
