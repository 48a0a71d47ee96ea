"""Dynamic batching of act requests: one batched predict per loaded model version.

Robots of a fleet send observations to one policy at the same time; run one at a time, their
requests queue behind each other and throughput stays that of a single robot. A ``Batcher`` belongs
to one ``LoadedModel`` (one version of one policy), so requests pinned to different versions never
share a batch. The first queued request waits for companions at most ``window_s`` (or until
``max_batch``), and all are answered by one ``predict_with_routing`` call in which each sample is
routed on its own observation and draws its noise from its own seed: every answer is what the
request alone would have got.

It waits for companions only while it expects some: the requests of the previous batch, whose
robots send their next observations as soon as they have their answers, and those that queued while
it ran. A lone robot therefore never waits for the window, and a fleet's requests are gathered into
one batch instead of settling into groups that take turns. A batch whose call fails is answered
request by request, so one request the model cannot serve fails alone.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from clare.data.schema import TASK
from service.core.errors import ApiError

log = logging.getLogger("clare.service.batching")

WAKE_S = 1.0  # a waiting request re-checks this often, whatever it was told


@dataclass(frozen=True)
class Prediction:
    """One request's share of a batched call: its chunk, routing and novelty, and the call's timing."""

    version: int
    actions: np.ndarray  # (H, A)
    routing: dict[str, Any]
    novelty: float | None
    inference_ms: float
    batch_size: int = 1
    queue_ms: float = 0.0


@dataclass(frozen=True)
class BatchSettings:
    """How long the first request of a batch may wait for companions, and the most a batch holds."""

    window_s: float = 0.005
    max_batch: int = 32

    def __post_init__(self) -> None:
        if self.window_s < 0 or self.max_batch < 1:
            raise ValueError(f"window_s must be >= 0 and max_batch >= 1, got {self}")


def _ignore(policy: str, value: int) -> None:
    """An observer's default: report nowhere."""


@dataclass(frozen=True)
class ServingObserver:
    """Where the serving path reports, each time with the policy's name: the change of a batcher's
    queue depth, the size of each batch it ran, and the version a holder swapped in (the metrics)."""

    queued: Callable[[str, int], None] = _ignore
    batched: Callable[[str, int], None] = _ignore
    served: Callable[[str, int], None] = _ignore


@dataclass
class Pending:
    """One request waiting in a batcher: a batch of one, its seed, and the future its answer goes to."""

    batch: dict[str, Any]
    seed: int | None
    future: Future[Prediction]
    queued_at: float


def merge(batches: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Batches of one (the policy batch format) stacked into one batch, in order."""
    import torch  # here, not at import: the API answers /healthz before torch is loaded

    merged: dict[str, Any] = {}
    for key in batches[0]:
        values = [b[key] for b in batches]
        if key == TASK:
            merged[key] = [task for value in values for task in value]
        else:
            merged[key] = torch.cat([torch.as_tensor(v) for v in values])
    return merged


def predict_batch(
    model: Any, version: int, batches: Sequence[dict[str, Any]], seeds: Sequence[int | None]
) -> list[Prediction]:
    """One call on the merged batches; sample i is routed on its own and draws its noise from
    ``seeds[i]``, so its chunk is what a call on ``batches[i]`` alone with that seed gives."""
    import torch

    batch = batches[0] if len(batches) == 1 else merge(batches)
    with torch.inference_mode():
        start = time.perf_counter()
        if hasattr(model, "predict_with_routing"):
            chunk, report = model.predict_with_routing(batch, seeds=list(seeds))
            samples = report.samples() if report.layers else [{} for _ in batches]
        else:
            chunk = model.predict_action_chunk(batch, seeds=list(seeds))
            samples = [{} for _ in batches]
        inference_ms = (time.perf_counter() - start) * 1000
    actions = chunk.detach().cpu().numpy()
    predictions = []
    for index, sample in enumerate(samples):
        novelty = sample.get("novelty")
        routing = sample.get("layers", {})
        predictions.append(
            Prediction(version, actions[index], routing, novelty, inference_ms, batch_size=len(batches))
        )
    return predictions


def check_finite(prediction: Prediction) -> Prediction:
    """The prediction itself, or the 422 a chunk with NaN or inf gets (never a NaN in an answer): the
    actions, the novelty score and every discriminator error of the routing report must be finite."""
    numbers = [
        np.asarray(prediction.actions, dtype=float),
        np.asarray([] if prediction.novelty is None else [prediction.novelty], dtype=float),
    ]
    for decision in prediction.routing.values():
        errors = decision.get("errors") if isinstance(decision, dict) else None
        if errors is not None:
            numbers.append(np.asarray(errors, dtype=float))
    if not all(np.isfinite(values).all() for values in numbers):
        raise ApiError(
            422,
            "non_finite_actions",
            "the model's action chunk for this observation is not finite; inputs far outside the "
            "range of the training data are the usual cause",
        )
    return prediction


class Batcher:
    """The queue of one loaded model version and its batches (see the module).

    No thread of its own: the calling thread that finds the model free leads, collects the queued
    requests (its own among them), runs their batch and answers them; the others wait, and one of
    them leads the next batch. A lone robot thus runs its own request at once, with no hand-over
    between threads, and a fleet's requests are served by whichever of their threads is free.
    """

    def __init__(
        self,
        model: Any,
        version: int,
        settings: BatchSettings,
        policy: str = "",
        observer: ServingObserver | None = None,
        lock: threading.Lock | None = None,
    ) -> None:
        self.model = model
        self.version = version
        self.settings = settings
        self.policy = policy
        self.observer = observer or ServingObserver()
        self._lead = lock or threading.Lock()  # held by the thread that runs the model
        self._mutex = threading.Lock()  # guards _pending and _expected
        self._arrived = threading.Condition(self._mutex)  # a request was queued (the leader waits)
        self._finished = threading.Condition(self._mutex)  # a batch was answered (the others wait)
        self._pending: deque[Pending] = deque()
        self._expected = 1

    def queued(self) -> int:
        """Requests waiting for a batch now."""
        with self._mutex:
            return len(self._pending)

    def predict(self, batch: dict[str, Any], seed: int | None) -> Prediction:
        """The answer to one request (a batch of one), from the batch it joins; raises its ApiError."""
        item = Pending(batch, seed, Future(), time.perf_counter())
        with self._mutex:
            self._pending.append(item)
            self._arrived.notify()
        self.observer.queued(self.policy, 1)
        while not item.future.done():
            if self._lead.acquire(blocking=False):
                try:
                    if not item.future.done():
                        items = self._collect()
                        self._serve(items)
                        with self._mutex:  # the next batch expects these back, and those that waited
                            self._expected = len(items) + len(self._pending)
                finally:
                    self._lead.release()
                    with self._mutex:
                        self._finished.notify_all()
                continue
            with self._mutex:
                if not item.future.done() and self._lead.locked():
                    self._finished.wait(WAKE_S)
        return item.future.result()

    def _collect(self) -> list[Pending]:
        """The oldest queued requests, up to max_batch, after waiting at most the window for as many as
        are expected: the previous batch's requests (their robots send the next ones as soon as they
        have their answers) and those that queued while it ran."""
        with self._mutex:
            wanted = min(self._expected, self.settings.max_batch)
            deadline = time.perf_counter() + self.settings.window_s
            while len(self._pending) < wanted:
                left = deadline - time.perf_counter()
                if left <= 0:
                    break
                self._arrived.wait(left)
            count = min(len(self._pending), self.settings.max_batch)
            items = [self._pending.popleft() for _ in range(count)]
        if items:
            self.observer.queued(self.policy, -count)
        return items

    def _serve(self, items: list[Pending]) -> None:
        """Answer every item; a batch whose call fails is retried item by item so only the culprit fails."""
        if not items:
            return
        started = time.perf_counter()
        try:
            predictions = predict_batch(
                self.model, self.version, [i.batch for i in items], [i.seed for i in items]
            )
        except Exception as error:  # the model failed: find out whose request it could not serve
            if len(items) > 1:
                for item in items:
                    self._serve([item])
                return
            items[0].future.set_exception(_inference_error(error))
            return
        self.observer.batched(self.policy, len(items))
        for item, prediction in zip(items, predictions, strict=True):
            queue_ms = (started - item.queued_at) * 1000
            try:
                item.future.set_result(check_finite(replace(prediction, queue_ms=queue_ms)))
            except ApiError as error:
                item.future.set_exception(error)


def _inference_error(error: Exception) -> ApiError:
    if isinstance(error, ApiError):
        return error
    log.error("act inference failed: %s: %s", type(error).__name__, error)
    return ApiError(503, "inference_failed", f"the model could not answer this observation: {error}")
