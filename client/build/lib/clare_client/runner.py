"""The robot-side action-chunk runner, in the style of LeRobot's async client and openpi's client.

The robot calls ``step(observation)`` once per control tick and executes the action it gets back.
The runner keeps a queue of upcoming actions; when the queue falls to ``refill_threshold`` actions it
sends the current observation for a new chunk, in a background thread when ``asynchronous``, so the
robot keeps executing queued actions while the request is in flight and never waits as long as the
round trip is shorter than the time the queued actions take to execute.

Every chunk is aligned to the tick of the observation it was computed from: action ``i`` of a chunk
requested at tick ``t`` is meant for tick ``t + i``. When it arrives at tick ``now``, its actions for
ticks already executed are dropped, those that overlap the queue are merged with it (``merge``), and
the rest are appended.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from clare_client.http import ActResult, ClareClient

Merge = Literal["newest", "oldest", "average"]
MERGES: tuple[str, ...] = ("newest", "oldest", "average")
Reply = np.ndarray | ActResult
ChunkSource = Callable[[Mapping[str, Any]], Reply]


@dataclass
class LatencyStats:
    """Round trips (ms) of the chunk requests, the server's own share, and what the robot felt."""

    requests: int = 0
    round_trip_ms: list[float] = field(default_factory=list)
    server_ms: list[float] = field(default_factory=list)
    stalls: int = 0  # ticks that found the queue empty (the first fill after a reset not counted)
    stall_ms: float = 0.0
    actions_executed: int = 0
    actions_dropped: int = 0  # arrived for ticks already executed
    actions_merged: int = 0  # overlapped queued actions

    def summary(self) -> dict[str, float | int | None]:
        """p50/p95/max of the round trips and the counters, JSON-ready."""

        def pct(values: list[float], q: float) -> float | None:
            return float(np.percentile(values, q)) if values else None

        return {
            "requests": self.requests,
            "round_trip_p50_ms": pct(self.round_trip_ms, 50),
            "round_trip_p95_ms": pct(self.round_trip_ms, 95),
            "round_trip_max_ms": max(self.round_trip_ms) if self.round_trip_ms else None,
            "server_p50_ms": pct(self.server_ms, 50),
            "stalls": self.stalls,
            "stall_ms": self.stall_ms,
            "actions_executed": self.actions_executed,
            "actions_dropped": self.actions_dropped,
            "actions_merged": self.actions_merged,
        }


@dataclass
class _Arrival:
    tick: int  # the tick of the observation the chunk was computed from
    actions: np.ndarray
    round_trip_ms: float
    server_ms: float | None


class ActionChunkRunner:
    """Turns a chunk source (one observation in, an (H, A) chunk out) into one action per tick.

    ``refill_threshold``: ask for the next chunk once at most this many actions are queued (0 means
    only when the queue is empty, i.e. execute each chunk fully). ``merge`` decides the overlap:
    ``newest`` takes the new chunk's actions, ``oldest`` keeps the queued ones, ``average`` blends
    ``(1 - new_weight) * queued + new_weight * new``.
    """

    def __init__(
        self,
        source: ChunkSource,
        *,
        refill_threshold: int = 4,
        merge: Merge = "average",
        new_weight: float = 0.5,
        asynchronous: bool = True,
    ) -> None:
        if refill_threshold < 0:
            raise ValueError(f"refill_threshold must be >= 0, got {refill_threshold}")
        if merge not in MERGES:
            raise ValueError(f"merge must be one of {MERGES}, got {merge!r}")
        if not 0.0 <= new_weight <= 1.0:
            raise ValueError(f"new_weight must be in [0, 1], got {new_weight}")
        self.source = source
        self.refill_threshold = refill_threshold
        self.merge = merge
        self.new_weight = new_weight
        self.asynchronous = asynchronous
        self.stats = LatencyStats()
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="chunk") if asynchronous else None
        self.reset()

    @classmethod
    def for_policy(
        cls,
        client: ClareClient,
        policy: str,
        task: str,
        *,
        version: int | None = None,
        seed: int | None = None,
        encoding: Literal["json", "msgpack"] = "msgpack",
        **options: Any,
    ) -> ActionChunkRunner:
        """A runner whose chunks come from ``client.act``; observations carry ``state`` and optionally
        ``images`` (camera -> H x W x 3 uint8)."""

        def source(observation: Mapping[str, Any]) -> ActResult:
            return client.act(
                policy,
                observation["state"],
                task,
                images=observation.get("images"),
                version=version,
                seed=seed,
                encoding=encoding,
            )

        return cls(source, **options)

    def __enter__(self) -> ActionChunkRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)

    def reset(self) -> None:
        """Forget queued actions and any chunk in flight (a new episode); statistics are kept."""
        self.tick = 0
        self._queue: deque[np.ndarray] = deque()
        self._pending: Future[_Arrival] | None = None
        self._started = False

    @property
    def queued(self) -> int:
        return len(self._queue)

    @property
    def in_flight(self) -> bool:
        return self._pending is not None and not self._pending.done()

    def step(self, observation: Mapping[str, Any]) -> np.ndarray:
        """The action to execute at this tick, given the robot's current observation."""
        self._absorb(block=False)
        began = time.perf_counter()
        starved = not self._queue
        if len(self._queue) <= self.refill_threshold and self._pending is None:
            self._request(observation)
            self._absorb(block=False)  # a synchronous request has arrived already
        while not self._queue:
            if self._pending is None:  # everything that arrived was stale: ask again, now
                self._request(observation)
            self._absorb(block=True)
        if starved and self._started:
            self.stats.stalls += 1
            self.stats.stall_ms += (time.perf_counter() - began) * 1000
        self._started = True
        action = self._queue.popleft()
        self.tick += 1
        self.stats.actions_executed += 1
        return action

    def _request(self, observation: Mapping[str, Any]) -> None:
        tick = self.tick
        snapshot = dict(observation)
        if self._executor is None:
            future: Future[_Arrival] = Future()
            try:
                future.set_result(self._fetch(tick, snapshot))
            except Exception as error:  # noqa: BLE001 - re-raised to the robot by _absorb
                future.set_exception(error)
            self._pending = future
        else:
            self._pending = self._executor.submit(self._fetch, tick, snapshot)

    def _fetch(self, tick: int, observation: Mapping[str, Any]) -> _Arrival:
        start = time.perf_counter()
        reply = self.source(observation)
        round_trip = (time.perf_counter() - start) * 1000
        if isinstance(reply, ActResult):
            actions, server_ms = reply.actions, reply.timing.total_ms
        else:
            actions, server_ms = reply, None
        chunk = np.asarray(actions, dtype=np.float32)
        if chunk.ndim != 2 or chunk.shape[0] == 0:
            raise ValueError(f"a chunk must have shape (horizon >= 1, action_dim), got {chunk.shape}")
        if not np.isfinite(chunk).all():
            raise ValueError("the chunk contains NaN or inf actions")
        return _Arrival(tick, chunk, round_trip, server_ms)

    def _absorb(self, block: bool) -> None:
        """Merge the chunk in flight into the queue if it has arrived (waiting for it when ``block``)."""
        pending = self._pending
        if pending is None or (not block and not pending.done()):
            return
        self._pending = None
        arrival = pending.result()  # a failed request raises here, in the robot's thread
        width = arrival.actions.shape[1]
        if self._queue and width != self._queue[0].shape[0]:
            raise ValueError(f"chunk action_dim {width} differs from the queued {self._queue[0].shape[0]}")
        self.stats.requests += 1
        self.stats.round_trip_ms.append(arrival.round_trip_ms)
        if arrival.server_ms is not None:
            self.stats.server_ms.append(arrival.server_ms)
        stale = self.tick - arrival.tick
        fresh = arrival.actions[stale:] if stale > 0 else arrival.actions
        self.stats.actions_dropped += min(max(stale, 0), len(arrival.actions))
        overlap = min(len(fresh), len(self._queue))
        self.stats.actions_merged += overlap
        for i in range(overlap):
            self._queue[i] = self._merged(self._queue[i], fresh[i])
        self._queue.extend(np.array(action) for action in fresh[overlap:])

    def _merged(self, queued: np.ndarray, new: np.ndarray) -> np.ndarray:
        if self.merge == "newest":
            return np.array(new)
        if self.merge == "oldest":
            return queued
        return ((1.0 - self.new_weight) * queued + self.new_weight * new).astype(np.float32)
