"""Dynamic batching of act requests: one batched predict per loaded model version.

Robots of a fleet send observations to one policy at the same time; run one at a time, their
requests queue behind each other and throughput stays that of a single robot. A ``Batcher`` belongs
to one ``LoadedModel`` (one version of one policy), so requests pinned to different versions never
share a batch. Its thread takes the first queued request, collects companions for at most
``window_s`` (or until ``max_batch``), and answers them all with one ``predict_with_routing`` call in
which each sample is routed on its own observation and draws its noise from its own seed: every
answer is what the request alone would have got.

It waits for companions only while it expects some: as many requests as the previous batch had. A
lone robot therefore never waits for the window, and a fleet's requests, which come back together
once their answers went out, are gathered into one batch. A batch whose call fails is answered
request by request, so one request the model cannot serve fails alone.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from clare.data.schema import TASK
from service.core.errors import ApiError

log = logging.getLogger("clare.service.batching")

IDLE_EXIT_S = 30.0  # a batcher's thread stops after this long without requests (a swapped-out version)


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

    window_s: float = 0.002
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
    """The prediction itself, or the 422 a chunk with NaN or inf gets (never a NaN in an answer)."""
    if not np.isfinite(prediction.actions).all():
        raise ApiError(
            422,
            "non_finite_actions",
            "the model's action chunk for this observation is not finite; inputs far outside the "
            "range of the training data are the usual cause",
        )
    return prediction


class Batcher:
    """The queue and the thread that serve one loaded model version in batches (see the module)."""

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
        self._lock = lock or threading.Lock()  # held while the model runs
        self._queue: queue.SimpleQueue[Pending] = queue.SimpleQueue()
        self._state = threading.Lock()  # guards _thread
        self._thread: threading.Thread | None = None
        self._expected = 1

    def submit(self, batch: dict[str, Any], seed: int | None) -> Future[Prediction]:
        """Queue one request (a batch of one); its future gets the Prediction or the ApiError."""
        future: Future[Prediction] = Future()
        with self._state:
            self._queue.put(Pending(batch, seed, future, time.perf_counter()))
            self.observer.queued(self.policy, 1)
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name=f"batcher-{self.policy}-v{self.version}", daemon=True
                )
                self._thread.start()
        return future

    def predict(self, batch: dict[str, Any], seed: int | None) -> Prediction:
        """Submit and wait for the answer (the act path, run off the event loop)."""
        return self.submit(batch, seed).result()

    def _take(self, timeout: float) -> Pending | None:
        try:
            item = self._queue.get(timeout=timeout) if timeout > 0 else self._queue.get_nowait()
        except queue.Empty:
            return None
        self.observer.queued(self.policy, -1)
        return item

    def _collect(self, first: Pending) -> list[Pending]:
        """``first`` and the requests that join it within the window, up to max_batch."""
        items = [first]
        deadline = first.queued_at + self.settings.window_s
        while len(items) < self.settings.max_batch:
            item = self._take(0)
            if item is None:
                left = deadline - time.perf_counter()
                if len(items) >= self._expected or left <= 0:
                    break
                item = self._take(left)
                if item is None:
                    break
            items.append(item)
        self._expected = len(items)
        return items

    def _run(self) -> None:
        while True:
            first = self._take(IDLE_EXIT_S)
            if first is None:
                with self._state:
                    if self._queue.empty():
                        self._thread = None
                        return
                continue
            items = [i for i in self._collect(first) if i.future.set_running_or_notify_cancel()]
            if items:
                self._serve(items)

    def _serve(self, items: list[Pending]) -> None:
        """Answer every item; a batch whose call fails is retried item by item so only the culprit fails."""
        started = time.perf_counter()
        try:
            with self._lock:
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
