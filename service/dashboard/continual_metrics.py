"""AUC, FWT and NBT of a success matrix r[n][m] as the service, the dashboard and the demo report them:
clare.bench.metrics' own (NBT of a single stage is None, "–" on the dashboard), and how to print NBT.
"""

from __future__ import annotations

from clare.bench.metrics import Metrics as ContinualMetrics
from clare.bench.metrics import compute as continual_metrics

__all__ = ["ContinualMetrics", "continual_metrics", "format_nbt"]


def format_nbt(nbt: float | None) -> str:
    return "undefined (one stage)" if nbt is None else f"{nbt:.3f}"
