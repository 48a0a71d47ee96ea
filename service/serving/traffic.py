"""Recent act calls per policy, kept in memory by the serving process: the act route records each
answered call, the dashboard reads them. One instance per app, held by its Services.

A bounded ring buffer per policy: recording is one append under a lock, so the act path pays nothing
noticeable, and memory stays fixed however long the service runs. Each API process sees only the
calls it answered; that is what a person watching one robot's traffic needs."""

from __future__ import annotations

import statistics
import threading
from collections import Counter, deque
from dataclasses import dataclass, field


@dataclass(frozen=True)
class ActCall:
    """One answered act request: when, which version, how long, how novel, which adapters fired."""

    at: float  # unix seconds
    version: int
    encoding: str
    total_ms: float
    inference_ms: float
    novelty: float | None
    adapters: dict[str, int | None]  # per expandable layer: the adapter that ran (None: none did)
    novel: bool | None = None  # novelty >= the threshold (None: a base model, no score)


@dataclass(frozen=True)
class TrafficSummary:
    """What the dashboard shows of a policy's recent calls (newest first).

    ``count`` is how many calls are kept (at most ``capacity``); ``total`` how many this process has
    answered since it started. The statistics are over the kept calls."""

    calls: list[ActCall]
    count: int
    latency_p50_ms: float | None
    latency_p95_ms: float | None
    novelty_mean: float | None
    total: int = 0
    capacity: int = 0
    novel_count: int = 0  # kept calls flagged novel
    scored_count: int = 0  # kept calls that had a novelty score (a base model has none)
    # layer -> adapter index (None: no adapter) -> how many of the recent calls it answered
    adapter_use: dict[str, dict[int | None, int]] = field(default_factory=dict)


def _percentile(sorted_values: list[float], q: float) -> float:
    index = min(len(sorted_values) - 1, max(0, round(q * (len(sorted_values) - 1))))
    return sorted_values[index]


class ActTraffic:
    """The last ``capacity`` act calls of every policy this process served."""

    def __init__(self, capacity: int = 200) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self._calls: dict[str, deque[ActCall]] = {}
        self._totals: Counter[str] = Counter()
        self._lock = threading.Lock()

    def record(self, policy: str, call: ActCall) -> None:
        """Keep one answered act call of ``policy`` (``service.serving.act.ActResult.call``)."""
        with self._lock:
            calls = self._calls.get(policy)
            if calls is None:
                calls = self._calls[policy] = deque(maxlen=self.capacity)
            calls.append(call)
            self._totals[policy] += 1

    def total(self, policy: str) -> int:
        """How many act calls of ``policy`` this process answered since it started (kept or not)."""
        with self._lock:
            return self._totals[policy]

    def recent(self, policy: str, limit: int | None = None) -> list[ActCall]:
        """Newest first."""
        with self._lock:
            calls = list(self._calls.get(policy, ()))
        calls.reverse()
        return calls if limit is None else calls[:limit]

    def summary(self, policy: str) -> TrafficSummary:
        with self._lock:
            calls = list(self._calls.get(policy, ()))
            total = self._totals[policy]
        calls.reverse()
        latencies = sorted(c.total_ms for c in calls)
        novelties = [c.novelty for c in calls if c.novelty is not None]
        use: dict[str, Counter[int | None]] = {}
        for call in calls:
            for layer, adapter in call.adapters.items():
                use.setdefault(layer, Counter())[adapter] += 1
        return TrafficSummary(
            calls=calls,
            count=len(calls),
            latency_p50_ms=_percentile(latencies, 0.5) if latencies else None,
            latency_p95_ms=_percentile(latencies, 0.95) if latencies else None,
            novelty_mean=statistics.fmean(novelties) if novelties else None,
            total=total,
            capacity=self.capacity,
            novel_count=sum(1 for c in calls if c.novel),
            scored_count=len(novelties),
            adapter_use={
                layer: dict(sorted(counts.items(), key=lambda kv: (kv[0] is None, kv[0] or 0)))
                for layer, counts in use.items()
            },
        )
