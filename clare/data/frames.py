"""Training frames: each frame's observation paired with the action chunk that starts there."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from clare.data.episodes import EpisodeDataset
from clare.data.schema import ACTION, STATE, TASK


class ActionChunkFrames(torch.utils.data.Dataset):
    """Frames of an EpisodeDataset with chunks of ``horizon`` future actions.

    Chunks that run past an episode's end repeat its last action and are flagged in
    ``action_is_pad``, as LeRobot does, so the loss can ignore them. Arrays are concatenated once,
    so ``batch(indices)`` gathers a training batch without per-item Python work.
    """

    def __init__(self, dataset: EpisodeDataset, horizon: int) -> None:
        self.schema = dataset.schema
        self.horizon = horizon
        self.cameras = dataset.schema.camera_names
        self.state = np.concatenate([e.state for e in dataset.episodes]).astype(np.float32)
        self.action = np.concatenate([e.action for e in dataset.episodes]).astype(np.float32)
        self.images = {cam: np.concatenate([e.images[cam] for e in dataset.episodes]) for cam in self.cameras}
        self.tasks: list[str] = []
        chunk_index = []
        is_pad = []
        start = 0
        offsets = np.arange(horizon)
        for episode in dataset.episodes:
            t = np.arange(episode.length)[:, None] + offsets[None, :]
            is_pad.append(t >= episode.length)
            chunk_index.append(start + np.minimum(t, episode.length - 1))
            self.tasks.extend([episode.task] * episode.length)
            start += episode.length
        self.chunk_index = np.concatenate(chunk_index)
        self.action_is_pad = np.concatenate(is_pad)

    def __len__(self) -> int:
        return int(self.state.shape[0])

    def batch(self, indices: Sequence[int] | np.ndarray) -> dict[str, torch.Tensor | list[str]]:
        """The batch of the given frame indices, in the policy's input format."""
        idx = np.asarray(indices, dtype=np.int64)
        batch: dict[str, torch.Tensor | list[str]] = {
            STATE: torch.from_numpy(self.state[idx]),
            ACTION: torch.from_numpy(self.action[self.chunk_index[idx]]),
            "action_is_pad": torch.from_numpy(self.action_is_pad[idx]),
            TASK: [self.tasks[i] for i in idx],
        }
        for cam in self.cameras:
            batch[self.schema.image_key(cam)] = torch.from_numpy(self.images[cam][idx])
        return batch

    def __getitem__(self, index: int) -> dict[str, torch.Tensor | str]:
        item = self.batch([index])
        return {key: value[0] for key, value in item.items()}
