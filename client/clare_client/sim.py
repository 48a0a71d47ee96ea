"""The simulator as the robot: a ``clare.sim.rollout`` chunk provider whose chunks come from the act
endpoint, one request per environment of the batch (act takes one observation), sent concurrently."""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from clare_client.http import ClareClient, Encoding
from clare_client.protocol import IMAGE_PREFIX, STATE_KEY, TASK_KEY


class ActChunks:
    """Chunks of ``policy`` at a pinned ``version`` (None: the newest) for every row of a batch.

    Each request carries its row's noise seed from the evaluation (``clare.sim.rollout.noise_seed``),
    so an evaluation through HTTP is paired with an in-process one and repeats exactly.
    ``latencies_ms`` keeps every request's round trip.

    ``state_keys`` ((key, size) pairs, in order: the policy's ``feature_schema["state_keys"]``) splits
    the simulator's state vector over a policy whose state is split, e.g. Meta-World's 39 values into
    ``observation.state`` (4) and ``observation.environment_state`` (35); the sizes must add up to the
    simulator's and include ``observation.state``. None sends the state as ``observation.state``.
    """

    def __init__(
        self,
        client: ClareClient,
        policy: str,
        *,
        version: int | None = None,
        concurrency: int = 2,
        encoding: Encoding = "msgpack",
        state_keys: Sequence[tuple[str, int]] | None = None,
    ) -> None:
        if concurrency < 1:
            raise ValueError(f"concurrency must be at least 1, got {concurrency}")
        self.state_keys = [(str(key), int(size)) for key, size in state_keys or ()]
        if self.state_keys and STATE_KEY not in dict(self.state_keys):
            raise ValueError(f"state_keys {self.state_keys} must include {STATE_KEY!r}")
        self.client = client
        self.policy = policy
        self.version = version
        self.encoding: Encoding = encoding
        self.latencies_ms: list[float] = []
        self.versions: set[int] = set()
        self._pool = ThreadPoolExecutor(concurrency, thread_name_prefix="act")

    def close(self) -> None:
        self._pool.shutdown(wait=True)

    def __enter__(self) -> ActChunks:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __call__(self, batch: dict[str, Any], seeds: Sequence[int]) -> np.ndarray:
        states = np.asarray(batch[STATE_KEY], dtype=np.float32)
        split = self._split(states)
        cameras = {
            key[len(IMAGE_PREFIX) :]: np.asarray(v)
            for key, v in batch.items()
            if key.startswith(IMAGE_PREFIX)
        }

        def one(row: int) -> np.ndarray:
            parts = {key: values[row] for key, values in split.items()}
            result = self.client.act(
                self.policy,
                parts.pop(STATE_KEY),
                batch[TASK_KEY][row],
                features=parts,
                images={camera: images[row] for camera, images in cameras.items()},
                version=self.version,
                seed=seeds[row],
                encoding=self.encoding,
            )
            self.latencies_ms.append(result.latency_ms)
            self.versions.add(result.model_version)
            return result.actions

        return np.stack(list(self._pool.map(one, range(len(states)))))

    def _split(self, states: np.ndarray) -> dict[str, np.ndarray]:
        """Each state key's columns of the batch's states (all of them as observation.state by default)."""
        if not self.state_keys:
            return {STATE_KEY: states}
        total = sum(size for _, size in self.state_keys)
        if total != states.shape[1]:
            keys = " + ".join(f"{key} ({size})" for key, size in self.state_keys)
            raise ValueError(f"state_keys {keys} = {total}, the simulator gives {states.shape[1]}")
        parts, offset = {}, 0
        for key, size in self.state_keys:
            parts[key] = states[:, offset : offset + size]
            offset += size
        return parts
