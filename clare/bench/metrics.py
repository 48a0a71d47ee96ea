"""Continual-learning metrics of a success matrix, exactly as the paper defines them (Sec. V-A.3).

``r[n][m]`` is the success rate on task n after stage m (rows = tasks, columns = stages, both in
learning order); entries with m < n are None, since task n has not been learned yet. The metrics are
in the matrix's own units (fractions or percentages); NBT is not clipped at zero, so a method whose
old tasks improve later gets a negative NBT. NBT and forgetting divide by N - 1: with one stage they
are undefined (None, null in JSON), not a 0 that reads as "forgets nothing".

Beside the paper's three: ``forgetting`` as the continual-learning literature defines it (Chaudhry
et al. 2018: per task, its best score before the last stage minus its final score, averaged over all
tasks but the last), and ``drops``, NBT with rises counted as zero, under its own name.
``routing_split`` divides NBT exactly between the stages at which a task's routing changed and the
others (NBT is a sum of stage-to-stage changes, so the two parts add up to it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

Matrix = Sequence[Sequence[float | None]]


class MatrixError(ValueError):
    """A success matrix that is not square lower-triangular-by-stage with finite numbers."""


@dataclass(frozen=True)
class Metrics:
    auc: float
    fwt: float
    nbt: float | None  # None: one stage, nothing can have been forgotten yet

    def to_dict(self) -> dict[str, float | None]:
        return asdict(self)


def validate_matrix(matrix: Matrix) -> list[list[float | None]]:
    """The matrix as lists of floats; MatrixError names the first bad row or entry."""
    if isinstance(matrix, str | bytes) or not isinstance(matrix, Sequence) or len(matrix) == 0:
        raise MatrixError("the success matrix must be a non-empty list of rows (one row per task)")
    size = len(matrix)
    rows: list[list[float | None]] = []
    for n, row in enumerate(matrix):
        if isinstance(row, str | bytes) or not isinstance(row, Sequence):
            raise MatrixError(f"row {n} is not a list")
        if len(row) != size:
            raise MatrixError(f"row {n} has {len(row)} entries; a matrix of {size} tasks needs {size} stages")
        values: list[float | None] = []
        for m, value in enumerate(row):
            if m < n:
                if value is not None:
                    raise MatrixError(f"r[{n}][{m}] must be null: task {n} is not learned before stage {n}")
                values.append(None)
                continue
            if value is None or isinstance(value, bool) or not isinstance(value, int | float):
                raise MatrixError(
                    f"r[{n}][{m}] must be a number (task {n} was learned by stage {m}), got {value!r}"
                )
            if not math.isfinite(value):
                raise MatrixError(f"r[{n}][{m}] is not finite: {value!r}")
            values.append(float(value))
        rows.append(values)
    return rows


def _learned(matrix: Matrix) -> list[list[float]]:
    """Row n holds r[n][n..N-1], the entries from the stage task n was learned onwards."""
    return [
        [value for value in row[n:] if value is not None] for n, row in enumerate(validate_matrix(matrix))
    ]


def auc(matrix: Matrix) -> float:
    """Mean over tasks of the task's mean success from the stage it was learned onwards."""
    rows = _learned(matrix)
    return sum(sum(row) / len(row) for row in rows) / len(rows)


def fwt(matrix: Matrix) -> float:
    """Mean success on each task right after learning it."""
    rows = _learned(matrix)
    return sum(row[0] for row in rows) / len(rows)


def nbt(matrix: Matrix) -> float | None:
    """Mean drop from a task's just-learned success to its success at later stages.

    The paper's formula divides by N - 1, so it is undefined (None) for a single stage.
    """
    rows = _learned(matrix)
    if len(rows) == 1:
        return None
    drops = [sum(row[0] - later for later in row[1:]) / (len(row) - 1) for row in rows[:-1]]
    return sum(drops) / len(drops)


def forgetting(matrix: Matrix) -> float | None:
    """The standard forgetting measure: the mean over tasks 1..N-1 of the task's best success at any
    stage before the last minus its success after the last stage. Undefined (None) for one stage."""
    rows = _learned(matrix)
    if len(rows) == 1:
        return None
    return sum(max(row[:-1]) - row[-1] for row in rows[:-1]) / (len(rows) - 1)


def drops(matrix: Matrix) -> float | None:
    """NBT with drops only: the mean over tasks of how far, on average over the later stages, each
    task fell below its just-learned success; a task that rose later counts as zero, so drops cannot
    hide behind rises. Undefined (None) for a single stage."""
    rows = _learned(matrix)
    if len(rows) == 1:
        return None
    drops = [sum(max(0.0, row[0] - later) for later in row[1:]) / (len(row) - 1) for row in rows[:-1]]
    return sum(drops) / len(drops)


def routing_split(matrix: Matrix, changed: Sequence[Sequence[bool | None]]) -> dict[str, float] | None:
    """NBT split by cause: ``changed[n][m]`` says whether task n's routing changed between stages m-1
    and m. NBT is the mean over tasks n < N of the mean over m > n of sum_{k=n+1..m} (r[n][k-1] -
    r[n][k]); each stage's change counts towards ``routing_changed`` or ``routing_unchanged``, and the
    two add up to NBT. None for one stage."""
    rows = _learned(matrix)
    if len(rows) == 1:
        return None
    parts = {"routing_changed": 0.0, "routing_unchanged": 0.0}
    for n, row in enumerate(rows[:-1]):
        later = len(row) - 1
        for k in range(1, len(row)):
            flag = changed[n][n + k]
            if flag is None:
                raise MatrixError(f"routing change of task {n} at stage {n + k} is unknown")
            # the change at stage n+k counts in every later entry m >= n+k: (later - k + 1) times
            share = (row[k - 1] - row[k]) * (later - k + 1) / later
            parts["routing_changed" if flag else "routing_unchanged"] += share
    return {name: value / (len(rows) - 1) for name, value in parts.items()}


def compute(matrix: Matrix) -> Metrics:
    return Metrics(auc=auc(matrix), fwt=fwt(matrix), nbt=nbt(matrix))


def all_metrics(
    matrix: Matrix, changed: Sequence[Sequence[bool | None]] | None = None
) -> dict[str, float | dict[str, float] | None]:
    """Every metric a results file records: the paper's three, forgetting, drops and, given a router's
    ``changed`` cells, NBT split by routing."""
    return {
        **compute(matrix).to_dict(),
        "forgetting": forgetting(matrix),
        "drops": drops(matrix),
        "nbt_by_routing": None if changed is None else routing_split(matrix, changed),
    }
