"""Dynamic batching of act requests: a batch answers every request as the request alone would be
answered (each sample routed on its own, noise from its own seed), versions never share a batch, and a
failing, non-finite or slow request leaves its batch-mates' answers alone."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest
import torch

from clare.continual import ClarePolicy
from service.core.errors import ApiError
from service.serving import act as acting
from service.serving.batching import Batcher, BatchSettings, Prediction, ServingObserver, merge
from service.serving.pool import ModelHolder
from tests.test_continual_support import (
    held_out_batch,
    small_config,
    synthesize_stage,
    tiny_base,
)
from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
)

# Batched and single calls run different matrix shapes, so float32 sums may round differently: at most
# a few ulps of the O(1) actions here (measured 6e-7); the routing decisions are identical.
ATOL = 1e-5
LIVENESS_S = 30  # only a bound against hanging; nothing is timed


def _model(stages: int = 3) -> ClarePolicy:
    model = ClarePolicy(tiny_base(text_encoder="hashed"), small_config())
    generator = torch.Generator().manual_seed(0)
    for _ in range(stages):
        synthesize_stage(model, {name: True for name in model.layer_names}, generator)
    return model


def _singles(count: int = 6) -> list[dict[str, Any]]:
    """Batches of one from three tasks' frames, each with an instruction of its own."""
    states = torch.cat([torch.as_tensor(held_out_batch(task, 2)["observation.state"]) for task in range(3)])
    return [{"observation.state": states[i : i + 1], "task": [f"task {i % 3}"]} for i in range(count)]


def _same_routing(got: dict[str, Any], alone: dict[str, Any]) -> None:
    """Per layer the same discriminator and adapter; errors equal to float tolerance (relative: they
    are norms of layer inputs, tens here)."""
    assert got.keys() == alone.keys()
    for layer, decision in alone.items():
        assert (got[layer]["discriminator"], got[layer]["adapter"]) == (
            decision["discriminator"],
            decision["adapter"],
        )
        np.testing.assert_allclose(got[layer]["errors"], decision["errors"], rtol=1e-5)


def _adapters(report: Any, index: int) -> list[int]:
    return [int(decision.adapter[index]) for decision in report.layers.values()]


def test_a_batch_gives_each_sample_the_chunk_and_routing_it_gets_alone() -> None:
    model = _model()
    singles = _singles()
    seeds = [11, 3, 3, 7, 0, 5]
    with torch.inference_mode():
        chunk, report = model.predict_with_routing(merge(singles), seeds=seeds)
        for i, (single, seed) in enumerate(zip(singles, seeds, strict=True)):
            alone, alone_report = model.predict_with_routing(single, seed=seed)
            torch.testing.assert_close(chunk[i : i + 1], alone, atol=ATOL, rtol=0)
            assert _adapters(report, i) == _adapters(alone_report, 0)
            batched, single_sample = report.samples()[i], alone_report.sample(0)
            _same_routing(batched["layers"], single_sample["layers"])
            assert batched["novelty"] == pytest.approx(single_sample["novelty"], abs=ATOL)
    # the batch really mixed routes, so each sample was routed on its own
    assert len({tuple(_adapters(report, i)) for i in range(len(singles))}) > 1
    # the same observation with the same seed twice in a batch: one chunk; another seed: another chunk
    torch.testing.assert_close(chunk[1], model.predict_action_chunk(singles[1], seed=3)[0], atol=ATOL, rtol=0)
    assert not torch.allclose(chunk[0], model.predict_action_chunk(singles[0], seed=12)[0], atol=1e-3)


def test_per_sample_seeds_are_checked() -> None:
    model = _model(stages=0)
    batch = merge(_singles(2))
    with pytest.raises(ValueError, match="one seed per sample"):
        model.predict_action_chunk(batch, seeds=[1])
    with pytest.raises(ValueError, match="not both"):
        model.predict_action_chunk(batch, seed=1, seeds=[1, 2])


class Gate:
    """A model wrapper whose first call waits until the test opens it, so later requests queue up; it
    records each call's batch size and the requests' first state value (their tag)."""

    def __init__(self, model: Any, fail_tag: float | None = None, nan_tag: float | None = None) -> None:
        self.model = model
        self.entered = threading.Event()
        self.open = threading.Event()
        self.calls: list[list[float]] = []
        self.fail_tag = fail_tag
        self.nan_tag = nan_tag

    def predict_with_routing(self, batch: dict[str, Any], **options: Any) -> Any:
        tags = [float(v) for v in batch["observation.state"][:, 0]]
        self.calls.append(tags)
        self.entered.set()
        assert self.open.wait(LIVENESS_S)
        if self.fail_tag in tags:
            raise RuntimeError("this observation breaks the model")
        chunk, report = self.model.predict_with_routing(batch, **options)
        if self.nan_tag in tags:
            chunk[tags.index(self.nan_tag)] = float("nan")
        return chunk, report


def _tagged(tag: float, index: int) -> dict[str, Any]:
    single = _singles()[index]
    state = single["observation.state"].clone()
    state[0, 0] = tag
    return {**single, "observation.state": state}


class Requests:
    """Requests sent from threads of their own, as the act route's worker threads send them."""

    def __init__(self, batcher: Batcher) -> None:
        self.batcher = batcher
        self.answers: dict[int, Prediction | ApiError] = {}
        self.threads: list[threading.Thread] = []

    def send(self, key: int, batch: dict[str, Any], seed: int) -> None:
        def ask() -> None:
            try:
                self.answers[key] = self.batcher.predict(batch, seed)
            except ApiError as error:
                self.answers[key] = error

        thread = threading.Thread(target=ask)
        thread.start()
        self.threads.append(thread)

    def wait(self) -> dict[int, Prediction | ApiError]:
        for thread in self.threads:
            thread.join(LIVENESS_S)
        return self.answers


def _queue_behind_a_primer(
    batcher: Batcher, gate: Gate, requests: list[tuple[dict[str, Any], int]]
) -> dict[int, Prediction | ApiError]:
    """One request enters the model and waits there; ``requests`` queue behind it, then it goes on."""
    sent = Requests(batcher)
    sent.send(-1, _tagged(-1.0, 0), 0)
    assert gate.entered.wait(LIVENESS_S)
    for key, (batch, seed) in enumerate(requests):
        sent.send(key, batch, seed)
    while batcher.queued() < len(requests):  # synchronisation only: every request is queued
        time.sleep(0.001)
    gate.open.set()
    answers = sent.wait()
    del answers[-1]
    return answers


def test_queued_requests_share_one_call_and_each_gets_its_own_answer() -> None:
    model = _model()
    gate = Gate(model)
    sizes: list[int] = []
    depth: list[int] = []
    observer = ServingObserver(
        queued=lambda policy, delta: depth.append(delta), batched=lambda policy, size: sizes.append(size)
    )
    batcher = Batcher(gate, 4, BatchSettings(window_s=0.0, max_batch=4), "arm", observer)
    requests = [(_tagged(float(i), i), 10 + i) for i in range(5)]
    answered = _queue_behind_a_primer(batcher, gate, requests)
    answers = [answered[key] for key in range(len(requests))]
    assert sizes == [1, 4, 1]  # the primer, then max_batch, then the rest
    assert sum(depth) == 0 and max(np.cumsum(depth)) == 5  # the queue depth went up to 5 and back
    for (batch, seed), answer in zip(requests, answers, strict=True):
        with torch.inference_mode():
            alone, report = model.predict_with_routing(batch, seed=seed)
        np.testing.assert_allclose(answer.actions, alone[0].numpy(), atol=ATOL, rtol=0)
        _same_routing(answer.routing, report.sample(0)["layers"])
        assert answer.version == 4
    assert [a.batch_size for a in answers] == [4, 4, 4, 4, 1]
    assert all(a.queue_ms > 0 for a in answers)


def test_a_failing_or_non_finite_request_fails_alone() -> None:
    model = _model()
    gate = Gate(model, fail_tag=2.0, nan_tag=3.0)
    batcher = Batcher(gate, 0, BatchSettings(window_s=0.0, max_batch=8))
    requests = [(_tagged(float(i), i), i) for i in range(5)]
    answers = _queue_behind_a_primer(batcher, gate, requests)
    failed, nan = answers[2], answers[3]
    assert isinstance(failed, ApiError) and (failed.status, failed.code) == (503, "inference_failed")
    assert isinstance(nan, ApiError) and (nan.status, nan.code) == (422, "non_finite_actions")
    for i in (0, 1, 4):
        with torch.inference_mode():
            alone = model.predict_action_chunk(requests[i][0], seed=i)
        answer = answers[i]
        assert isinstance(answer, Prediction)
        np.testing.assert_allclose(answer.actions, alone[0].numpy(), atol=ATOL)
    assert gate.calls[1] == [0.0, 1.0, 2.0, 3.0, 4.0]  # they were batched, then retried one by one
    assert sorted(map(tuple, gate.calls[2:])) == [(0.0,), (1.0,), (2.0,), (3.0,), (4.0,)]


def test_versions_never_share_a_batch() -> None:
    models = {version: Gate(_model(stages=version)) for version in (1, 2)}
    holder = ModelHolder(7, lambda policy_id, version: models[version], batching=BatchSettings(0.05, 16))
    current = holder.ensure_current(2)
    pinned = holder.pinned(1)
    for gate in models.values():
        gate.open.set()
    answers: dict[int, list[Prediction]] = {1: [], 2: []}

    def ask(loaded: Any, tag: float) -> None:
        answers[loaded.version].append(loaded.batcher.predict(_tagged(tag, int(tag) % 6), int(tag)))

    threads = [threading.Thread(target=ask, args=(current if i % 2 else pinned, float(i))) for i in range(12)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(LIVENESS_S)
    assert {a.version for a in answers[1]} == {1} and {a.version for a in answers[2]} == {2}
    assert len(answers[1]) == len(answers[2]) == 6
    # each version's model saw exactly the requests pinned to it
    assert sorted(t for call in models[1].calls for t in call) == [float(i) for i in range(0, 12, 2)]
    assert sorted(t for call in models[2].calls for t in call) == [float(i) for i in range(1, 12, 2)]


def test_a_slow_request_does_not_hold_up_the_others(api: Api, monkeypatch: pytest.MonkeyPatch) -> None:
    """A request whose body is still being read (decoded) joins a later batch; the others are answered
    meanwhile, and it is answered too once it is read."""
    api.create_policy("arm", STATE_SCHEMA)
    pool = api.app.state.services.pool
    release = threading.Event()
    decode = acting.decode

    def slow_decode(body: bytes, media_type: str, schema: Any) -> Any:
        if b"slow" in body:
            assert release.wait(LIVENESS_S)
        return decode(body, media_type, schema)

    monkeypatch.setattr(acting, "decode", slow_decode)

    def body(task: str, seed: int) -> bytes:
        return (
            f'{{"observation": {{"observation.state": [0.1, -0.2, 0.3, 0.0]}}, "task": "{task}", '
            f'"seed": {seed}}}'
        ).encode()

    results: dict[str, acting.ActResult] = {}

    def ask(task: str, seed: int) -> None:
        results[task] = acting.act(pool, "arm", body(task, seed), "application/json", 0.0)

    slow = threading.Thread(target=ask, args=("slow", 1))
    slow.start()
    fast = [threading.Thread(target=ask, args=(f"fast {i}", i)) for i in range(4)]
    for thread in fast:
        thread.start()
    for thread in fast:
        thread.join(LIVENESS_S)
    assert sorted(results) == [f"fast {i}" for i in range(4)]  # answered while the slow one is read
    release.set()
    slow.join(LIVENESS_S)
    assert "slow" in results and np.isfinite(results["slow"].prediction.actions).all()
    alone = acting.act(pool, "arm", body("slow", 1), "application/json", 0.0)
    np.testing.assert_allclose(results["slow"].prediction.actions, alone.prediction.actions, atol=ATOL)


def test_the_next_batch_waits_for_the_robots_of_the_last_one() -> None:
    """After a batch, the batcher expects its robots back (and those that queued meanwhile) and gathers
    them into one batch instead of running whoever came first; the window only bounds the wait."""
    model = _model(stages=1)
    gate = Gate(model)
    sizes: list[int] = []
    observer = ServingObserver(batched=lambda policy, size: sizes.append(size))
    batcher = Batcher(gate, 0, BatchSettings(window_s=LIVENESS_S, max_batch=8), "arm", observer)
    sent = Requests(batcher)
    sent.send(-1, _tagged(-1.0, 0), 0)
    assert gate.entered.wait(LIVENESS_S)
    for key in range(3):
        sent.send(key, _tagged(float(key), key), key)
    while batcher.queued() < 3:  # synchronisation only
        time.sleep(0.001)
    gate.open.set()
    sent.threads[0].join(LIVENESS_S)  # the primer's answer is out: its robot comes back
    sent.send(3, _tagged(3.0, 3), 3)
    sent.wait()
    assert sizes == [1, 4]  # the three that waited, joined by the primer's robot
    second = Requests(batcher)
    for key in range(4):
        second.send(key, _tagged(float(key), key), key)
    assert all(isinstance(answer, Prediction) for answer in second.wait().values())
    assert sizes == [1, 4, 4]
