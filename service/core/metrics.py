"""Prometheus metrics of one app instance (its own registry, so several apps in one process, as in
the tests, never collide).

Several API processes (``clare serve --workers N``) run in prometheus_client's multiprocess mode:
``PROMETHEUS_MULTIPROC_DIR`` is set before any of them starts, every process writes its samples to
files there, and a scrape of any one process reads them all, so counts and histograms are summed over
the processes, the act queue depth too, and the version each process serves is reported with its
``pid``. What is read from the registry at scrape time (the stage queue) is reported once.
"""

from __future__ import annotations

import atexit
import os
from collections.abc import Callable, Iterator

from prometheus_client import CollectorRegistry, Gauge, Histogram, generate_latest, multiprocess
from prometheus_client import values as sample_values
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
MULTIPROCESS_ENV = "PROMETHEUS_MULTIPROC_DIR"


def multiprocess_dir() -> str | None:
    """The directory of multiprocess mode, or None when this process reports alone: also when the
    variable was set only after prometheus_client was imported, which then keeps samples in memory."""
    directory = os.environ.get(MULTIPROCESS_ENV)
    return directory if directory and sample_values.ValueClass is not sample_values.MutexValue else None


class _Callback(Collector):
    """A gauge family whose samples are computed at scrape time."""

    def __init__(
        self, name: str, doc: str, labels: list[str], read: Callable[[], dict[tuple[str, ...], float]]
    ) -> None:
        self.name, self.doc, self.labels, self.read = name, doc, labels, read

    def collect(self) -> Iterator[GaugeMetricFamily]:
        family = GaugeMetricFamily(self.name, self.doc, labels=self.labels)
        for values, value in self.read().items():
            family.add_metric(list(values), value)
        yield family


class Metrics:
    """The service's metrics; the serving path reports through ``observe_queue``, ``observe_batch``
    and ``observe_served`` (a ``service.serving.batching.ServingObserver``)."""

    def __init__(self, queue_depth: Callable[[], int]) -> None:
        self.registry = CollectorRegistry()
        directory = multiprocess_dir()
        self.multiprocess = directory is not None
        self.request_latency = Histogram(
            "clare_http_request_duration_seconds",
            "HTTP request latency by route template.",
            ["method", "route", "status"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.act_latency = Histogram(
            "clare_act_duration_seconds",
            "Server-side act latency (decode + queue + inference).",
            ["policy", "encoding"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.inference_latency = Histogram(
            "clare_act_inference_seconds",
            "Model inference time of act requests (the batched call that answered each).",
            ["policy"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.act_queue_depth = Gauge(
            "clare_act_queue_depth",
            "Act requests waiting for a batched model call, per policy (all API processes).",
            ["policy"],
            multiprocess_mode="livesum",
            registry=self.registry,
        )
        self.act_batch_size = Histogram(
            "clare_act_batch_size",
            "Act requests answered by one batched model call.",
            ["policy"],
            buckets=BATCH_BUCKETS,
            registry=self.registry,
        )
        self.model_version_served = Gauge(
            "clare_model_version_served",
            "Model version this process serves, per policy (per pid with several API processes).",
            ["policy"],
            multiprocess_mode="liveall",
            registry=self.registry,
        )
        self.scrape_time = _Callback(
            "clare_stage_queue_depth",
            "Stages queued and not yet running.",
            [],
            lambda: {(): float(queue_depth())},
        )
        self.registry.register(self.scrape_time)
        if directory is not None:  # this process's live gauges leave the sums when it exits
            atexit.register(multiprocess.mark_process_dead, os.getpid(), directory)

    def observe_queue(self, policy: str, delta: int) -> None:
        """Requests joined (+) or left (-) a batcher's queue: the depth is their running sum."""
        self.act_queue_depth.labels(policy).inc(delta)

    def observe_batch(self, policy: str, size: int) -> None:
        """One batched model call answered ``size`` requests."""
        self.act_batch_size.labels(policy).observe(size)

    def observe_served(self, policy: str, version: int) -> None:
        """This process swapped ``version`` in: set at the swap, so every process reports its own."""
        self.model_version_served.labels(policy).set(version)

    def render(self) -> bytes:
        """The exposition text: this process's registry, or in multiprocess mode every process's."""
        if not self.multiprocess:
            return generate_latest(self.registry)
        combined = CollectorRegistry()
        multiprocess.MultiProcessCollector(combined)
        combined.register(self.scrape_time)
        return generate_latest(combined)
