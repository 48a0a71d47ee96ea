"""What evaluation noise alone puts into NBT and drops-only forgetting: the figures a method that
forgets nothing would show, measured with the same rollouts on tasks of the same success rates.

Each cell of a success matrix is a rate over ``rollouts`` episodes, so it is a binomial draw around
the policy's true rate. NBT is signed and averages that noise out to zero; its spread is what a run
can resolve. Forgetting counts drops only (``clare.bench.metrics.forgetting``), so the noise does not
average out: a policy whose every task keeps its rate still shows a positive forgetting, about
E[max(0, X - Y)] per comparison. ``no_change`` draws matrices under that null hypothesis (task n's rate
is the mean of its row, every cell an independent draw) and returns both metrics' mean and spread, so
a target such as "forgetting <= 2" can be read against the floor the evaluation itself sets.

Under paired evaluation a cell whose episodes replayed the previous stage's exactly (``replayed``) is
no new draw: the null copies the previous cell there, so only cells that were redrawn add noise.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from clare.bench.metrics import Matrix, drops, forgetting, nbt, validate_matrix


@dataclass(frozen=True)
class NoChange:
    """NBT, forgetting and drops of matrices drawn under "nothing forgotten" (fractions, like the
    metrics)."""

    rollouts: int
    draws: int
    nbt_mean: float
    nbt_sd: float
    forgetting_mean: float
    forgetting_sd: float
    drops_mean: float
    drops_sd: float
    redrawn_cells: int  # cells after the one where a task was learned that were drawn anew

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def no_change(
    matrix: Matrix,
    rollouts: int,
    draws: int = 4000,
    seed: int = 0,
    replayed: Sequence[Sequence[bool | None]] | None = None,
) -> NoChange:
    """The null distribution of NBT, forgetting and drops for ``matrix``'s tasks (see the module): each
    task's rate is the mean of its row, each cell ``Binomial(rollouts, rate) / rollouts`` or, where
    ``replayed[n][m]``, the cell before it; ``draws`` matrices from ``numpy.random.default_rng(seed)``.
    The matrix needs at least two stages."""
    if rollouts < 1 or draws < 2:
        raise ValueError(f"rollouts must be >= 1 and draws >= 2, got {rollouts} and {draws}")
    rows = validate_matrix(matrix)
    size = len(rows)
    if size < 2:
        raise ValueError("NBT and forgetting need at least two stages")
    rates = [float(np.mean([v for v in row if v is not None])) for row in rows]
    copies = [[bool(replayed and replayed[n][m]) for m in range(size)] for n in range(size)]
    rng = np.random.default_rng(seed)
    nbts, forgets, dropped = [], [], []
    for _ in range(draws):
        drawn: list[list[float | None]] = []
        for n in range(size):
            row: list[float | None] = [None] * n + list(rng.binomial(rollouts, rates[n], size - n) / rollouts)
            for m in range(n + 1, size):
                if copies[n][m]:
                    row[m] = row[m - 1]
            drawn.append(row)
        nbts.append(nbt(drawn))
        forgets.append(forgetting(drawn))
        dropped.append(drops(drawn))
    redrawn = sum(1 for n in range(size) for m in range(n + 1, size) if not copies[n][m])
    return NoChange(
        rollouts,
        draws,
        float(np.mean(nbts)),
        float(np.std(nbts)),
        float(np.mean(forgets)),
        float(np.std(forgets)),
        float(np.mean(dropped)),
        float(np.std(dropped)),
        redrawn,
    )
