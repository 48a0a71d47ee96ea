"""AUC, FWT and NBT of a success matrix r[n][m] as the service, the dashboard and the demo report them.

The values are clare.bench.metrics', except NBT of a single stage: its formula divides by N - 1, so
with one stage nothing can have been forgotten yet and NBT is undefined, reported as None (null in
JSON, "–" on the dashboard) rather than a 0 that reads as "forgets nothing".
"""

from __future__ import annotations

from dataclasses import dataclass

from clare.bench.metrics import Matrix, compute


@dataclass(frozen=True)
class ContinualMetrics:
    auc: float
    fwt: float
    nbt: float | None  # None: one stage, nothing to forget yet

    def to_dict(self) -> dict[str, float | None]:
        return {"auc": self.auc, "fwt": self.fwt, "nbt": self.nbt}


def continual_metrics(matrix: Matrix) -> ContinualMetrics:
    """The metrics of ``matrix`` (rows: tasks, columns: stages), NBT None for one stage."""
    metrics = compute(matrix)
    return ContinualMetrics(auc=metrics.auc, fwt=metrics.fwt, nbt=metrics.nbt if len(matrix) > 1 else None)


def format_nbt(nbt: float | None) -> str:
    return "undefined (one stage)" if nbt is None else f"{nbt:.3f}"
