"""Continual-learning metrics of a success matrix, exactly as the paper defines them (Sec. V-A.3).

``r[n][m]`` is the success rate on task n after stage m (rows = tasks, columns = stages, both in
learning order); entries with m < n are None, since task n has not been learned yet. The metrics are
in the matrix's own units (fractions or percentages); NBT is not clipped at zero, so a method whose
old tasks improve later gets a negative NBT. NBT and forgetting divide by N - 1: with one stage they
are undefined (None, null in JSON), not a 0 that reads as "forgets nothing".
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
    """NBT with drops only: the mean over tasks of how far, on average over the later stages, each
    task fell below its just-learned success; a task that rose later counts as zero, so drops cannot
    hide behind rises. Undefined (None) for a single stage."""
    rows = _learned(matrix)
    if len(rows) == 1:
        return None
    drops = [sum(max(0.0, row[0] - later) for later in row[1:]) / (len(row) - 1) for row in rows[:-1]]
    return sum(drops) / len(drops)


def compute(matrix: Matrix) -> Metrics:
    return Metrics(auc=auc(matrix), fwt=fwt(matrix), nbt=nbt(matrix))
