"""The action-chunk runner: refill at the threshold, chunks aligned to their observation's tick,
overlaps merged as configured, no waiting while a request is in flight, latency statistics and errors
surfaced to the robot."""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

import httpx
import numpy as np
import pytest

from clare_client import ActionChunkRunner, ClareClient, msgpack_numpy

HORIZON = 6


class Source:
    """A fake policy: the chunk for an observation at tick t is [t*10, t*10+1, ...] in one dimension,
    so every action says which request produced it and for which offset."""

    def __init__(self, horizon: int = HORIZON) -> None:
        self.horizon = horizon
        self.ticks: list[int] = []

    def __call__(self, observation: Mapping[str, Any]) -> np.ndarray:
        tick = int(observation["tick"])
        self.ticks.append(tick)
        return (tick * 10 + np.arange(self.horizon, dtype=np.float32))[:, None]


def _run(runner: ActionChunkRunner, ticks: int) -> list[float]:
    return [float(runner.step({"tick": runner.tick})[0]) for _ in range(ticks)]


def test_threshold_zero_executes_each_chunk_fully_before_asking_again() -> None:
    source = Source()
    runner = ActionChunkRunner(source, refill_threshold=0, asynchronous=False)
    actions = _run(runner, 2 * HORIZON)
    assert source.ticks == [0, HORIZON]
    assert actions == [0, 1, 2, 3, 4, 5, 60, 61, 62, 63, 64, 65]
    assert runner.stats.requests == 2 and runner.stats.actions_merged == 0
    assert runner.stats.stalls == 1  # the second chunk was fetched on an empty queue


@pytest.mark.parametrize(
    ("merge", "expected"),
    [
        # Refill at tick 4 (2 queued: 4, 5); the new chunk [40..45] is aligned to tick 4.
        ("newest", [0, 1, 2, 3, 40, 41, 42, 43]),
        ("oldest", [0, 1, 2, 3, 4, 5, 42, 43]),
        ("average", [0, 1, 2, 3, 22, 23, 42, 43]),
    ],
)
def test_overlapping_chunks_merge_as_configured(merge: str, expected: list[float]) -> None:
    source = Source()
    runner = ActionChunkRunner(source, refill_threshold=2, merge=merge, asynchronous=False)  # type: ignore[arg-type]
    assert _run(runner, 8) == expected
    assert source.ticks[:2] == [0, 4]
    assert runner.stats.actions_merged == 2 and runner.stats.stalls == 0
    assert runner.queued == HORIZON - 4


def test_weighted_average_uses_the_new_weight() -> None:
    runner = ActionChunkRunner(
        Source(), refill_threshold=2, merge="average", new_weight=0.25, asynchronous=False
    )
    assert _run(runner, 5)[4] == pytest.approx(0.75 * 4 + 0.25 * 40)


class Gate:
    """A source whose requests block until the test opens the gate, to play a slow network."""

    def __init__(self) -> None:
        self.inner = Source()
        self.release = threading.Event()
        self.started = threading.Event()

    def __call__(self, observation: Mapping[str, Any]) -> np.ndarray:
        if observation["tick"] > 0:
            self.started.set()
            assert self.release.wait(10), "the test never released the request"
        return self.inner(observation)


def test_the_robot_keeps_executing_while_a_request_is_in_flight_and_stale_actions_are_dropped() -> None:
    gate = Gate()
    with ActionChunkRunner(gate, refill_threshold=3, merge="oldest") as runner:
        assert _run(runner, 3) == [0, 1, 2]
        assert _run(runner, 1) == [3]  # tick 3 found 3 queued: the refill went out
        assert gate.started.wait(10) and runner.in_flight
        assert _run(runner, 2) == [4, 5]  # still in flight: queued actions keep coming, no waiting
        assert runner.queued == 0 and runner.stats.stalls == 0
        gate.release.set()
        runner._pending.result(timeout=10)  # type: ignore[union-attr]
        # The chunk was computed at tick 3; ticks 3..5 are past, so its actions 30..32 are dropped.
        assert _run(runner, 1) == [33]
        assert runner.stats.actions_dropped == 3 and runner.stats.stalls == 0
        assert _run(runner, 2) == [34, 35]  # "oldest" keeps them whenever the next chunk lands
    summary = runner.stats.summary()
    assert summary["requests"] >= 2 and summary["round_trip_max_ms"] >= summary["round_trip_p50_ms"] >= 0


def test_a_chunk_that_arrives_entirely_stale_is_replaced_by_a_fresh_request() -> None:
    gate = Gate()
    with ActionChunkRunner(gate, refill_threshold=1, merge="newest") as runner:
        _run(runner, 6)  # the refill goes out at tick 5, with 1 action queued
        assert gate.started.wait(10)
        gate.release.set()
        runner._pending.result(timeout=10)  # type: ignore[union-attr]
        runner.tick += HORIZON  # the robot ran far ahead meanwhile: the chunk is all in the past
        action = runner.step({"tick": runner.tick})
        assert gate.inner.ticks[-2:] == [5, 12] and action[0] == 120
        assert runner.stats.actions_dropped == HORIZON and runner.stats.stalls == 1


def test_errors_reach_the_robot_and_bad_settings_are_rejected() -> None:
    def broken(observation: Mapping[str, Any]) -> np.ndarray:
        raise ConnectionError("server down")

    with pytest.raises(ConnectionError, match="server down"):
        ActionChunkRunner(broken, asynchronous=False).step({"tick": 0})
    with ActionChunkRunner(broken) as runner, pytest.raises(ConnectionError):
        runner.step({"tick": 0})
    with pytest.raises(ValueError, match="shape"):
        ActionChunkRunner(lambda o: np.zeros(3), asynchronous=False).step({})
    with pytest.raises(ValueError, match="NaN"):
        ActionChunkRunner(lambda o: np.full((2, 2), np.nan), asynchronous=False).step({})
    for options, message in (
        ({"refill_threshold": -1}, "refill_threshold"),
        ({"merge": "max"}, "merge"),
        ({"new_weight": 2.0}, "new_weight"),
    ):
        with pytest.raises(ValueError, match=message):
            ActionChunkRunner(Source(), **options)  # type: ignore[arg-type]


def test_reset_forgets_the_queue_but_keeps_statistics() -> None:
    source = Source()
    runner = ActionChunkRunner(source, refill_threshold=0, asynchronous=False)
    _run(runner, 2)
    runner.reset()
    assert runner.queued == 0 and runner.tick == 0
    assert _run(runner, 1) == [0] and runner.stats.requests == 2 and runner.stats.stalls == 0


def test_runner_over_a_mock_transport_records_server_time() -> None:
    def server(request: httpx.Request) -> httpx.Response:
        body = msgpack_numpy.unpackb(request.content)
        state = body["observation"]["observation.state"]
        chunk = np.repeat(state[None, :2], HORIZON, axis=0).astype(np.float32)
        reply = {
            "policy": "arm",
            "model_version": 1,
            "actions": chunk,
            "routing": {},
            "novelty": 0.5,
            "timing": {"decode_ms": 0.1, "inference_ms": 2.0, "total_ms": 2.5},
        }
        return httpx.Response(
            200, content=msgpack_numpy.packb(reply), headers={"Content-Type": "application/msgpack"}
        )

    client = ClareClient("http://robot-server", "key", transport=httpx.MockTransport(server))
    runner = ActionChunkRunner.for_policy(client, "arm", "push", refill_threshold=0, asynchronous=False)
    action = runner.step({"state": np.asarray([1.0, 2.0, 3.0])})
    np.testing.assert_array_equal(action, [1.0, 2.0])
    assert runner.stats.server_ms == [2.5] and runner.stats.round_trip_ms[0] > 0
