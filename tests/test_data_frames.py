from __future__ import annotations

import numpy as np
import pytest

from clare.data import DatasetError, Episode, EpisodeDataset, FeatureSchema
from clare.data.frames import ActionChunkFrames


def _dataset(lengths: list[int]) -> EpisodeDataset:
    schema = FeatureSchema(state_dim=3, action_dim=2, cameras={"front": (4, 5)})
    episodes = []
    offset = 0
    for n, length in enumerate(lengths):
        action = (offset + np.arange(length, dtype=np.float32))[:, None].repeat(2, axis=1)
        episodes.append(
            Episode(
                task=f"task {n}",
                state=np.zeros((length, 3), np.float32),
                action=action,
                images={"front": np.zeros((length, 4, 5, 3), np.uint8)},
            )
        )
        offset += 100
    return EpisodeDataset(schema=schema, episodes=episodes)


def test_chunks_stay_inside_their_episode_and_flag_padding() -> None:
    frames = ActionChunkFrames(_dataset([3, 4]), horizon=4)
    assert len(frames) == 7
    batch = frames.batch([1, 3])
    np.testing.assert_array_equal(batch["action"][0, :, 0].numpy(), [1, 2, 2, 2])
    np.testing.assert_array_equal(batch["action_is_pad"][0].numpy(), [False, False, True, True])
    np.testing.assert_array_equal(batch["action"][1, :, 0].numpy(), [100, 101, 102, 103])
    assert not batch["action_is_pad"][1].any()
    assert batch["task"] == ["task 0", "task 1"]
    assert tuple(batch["observation.images.front"].shape) == (2, 4, 5, 3)


def test_validation_names_the_bad_feature() -> None:
    dataset = _dataset([3])
    dataset.validate()
    dataset.episodes[0].state[1, 2] = np.nan
    with pytest.raises(DatasetError, match="observation.state contains NaN") as error:
        dataset.validate()
    assert error.value.code == "non_finite"
    dataset.episodes[0].state = np.zeros((3, 4), np.float32)
    with pytest.raises(DatasetError, match=r"shape \(3, 4\), expected \(3, 3\)"):
        dataset.validate()


def test_schema_round_trips_through_a_dict() -> None:
    schema = FeatureSchema(state_dim=39, action_dim=4, cameras={"corner": (64, 64), "wrist": (32, 48)})
    assert FeatureSchema.from_dict(schema.to_dict()) == schema
    assert list(schema.features()) == [
        "observation.state",
        "observation.images.corner",
        "observation.images.wrist",
        "action",
    ]
