"""Prometheus metrics of one app instance (its own registry, so several apps in one process, as in
the tests, never collide)."""

from __future__ import annotations

from collections.abc import Callable, Iterator

from prometheus_client import CollectorRegistry, Gauge, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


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
    def __init__(
        self,
        queue_depth: Callable[[], int],
        served_versions: Callable[[], dict[str, int]],
    ) -> None:
        self.registry = CollectorRegistry()
        self.request_latency = Histogram(
            "clare_http_request_duration_seconds",
            "HTTP request latency by route template.",
            ["method", "route", "status"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.act_latency = Histogram(
            "clare_act_duration_seconds",
            "Server-side act latency (decode + inference).",
            ["policy", "encoding"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.inference_latency = Histogram(
            "clare_act_inference_seconds",
            "Model inference time of act requests.",
            ["policy"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        queue = Gauge("clare_stage_queue_depth", "Stages queued and not yet running.", registry=self.registry)
        queue.set_function(lambda: float(queue_depth()))
        self.registry.register(
            _Callback(
                "clare_model_version_served",
                "Model version this process serves, per policy.",
                ["policy"],
                lambda: {(name,): float(v) for name, v in served_versions().items()},
            )
        )

    def render(self) -> bytes:
        return generate_latest(self.registry)
