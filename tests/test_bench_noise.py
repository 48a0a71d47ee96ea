"""The no-change null of NBT and forgetting (clare.bench.noise): exact where rates leave no noise, the
binomial formula's spread for NBT, the exact E[max(0, X - Y)] for forgetting over two stages, and a
floor that falls as rollouts grow."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clare.bench.noise import no_change


def _matrix(rates: list[float]) -> list[list[float | None]]:
    size = len(rates)
    return [[None] * n + [rates[n]] * (size - n) for n in range(size)]


def test_certain_outcomes_leave_no_noise() -> None:
    null = no_change(_matrix([1.0, 0.0, 1.0]), rollouts=30, draws=50)
    assert (null.nbt_mean, null.nbt_sd, null.forgetting_mean, null.drops_mean, null.drops_sd) == (0,) * 5


def test_nbt_is_centred_on_zero_with_the_binomial_spread() -> None:
    size, p, n = 5, 0.5, 30
    null = no_change(_matrix([p] * size), rollouts=n, draws=8000, seed=1)
    # NBT = mean over tasks j < N-1 of X_jj - mean of the later X_jm: independent cells, so
    later = [size - 1 - j for j in range(size - 1)]
    expected = math.sqrt(sum(p * (1 - p) / n * (1 + 1 / k) for k in later)) / (size - 1)
    assert null.nbt_sd == pytest.approx(expected, rel=0.05)
    assert abs(null.nbt_mean) < 3 * expected / math.sqrt(8000)


def test_drops_over_two_stages_are_the_expected_positive_part_of_a_difference() -> None:
    p, n = 0.8, 30
    null = no_change([[p, p], [None, p]], rollouts=n, draws=20000, seed=2)
    k = np.arange(n + 1)
    pmf = np.array([math.comb(n, int(i)) * p**i * (1 - p) ** (n - i) for i in k])
    exact = sum(pmf[a] * pmf[b] * max(0, a - b) for a in k for b in k) / n
    assert null.drops_mean == pytest.approx(exact, abs=3 * null.drops_sd / math.sqrt(20000))
    assert exact > 0.03  # a task that kept its 80% still "drops" 3-4 points at 30 rollouts
    # the standard forgetting of two stages is r00 - r01 itself: centred on zero
    assert abs(null.forgetting_mean) < 3 * null.forgetting_sd / math.sqrt(20000)


def test_replayed_cells_add_no_noise() -> None:
    """Under paired evaluation a cell whose episodes replayed the previous stage's is that cell again."""
    matrix = _matrix([0.6, 0.5, 0.7])
    every = [[None, True, True], [None, None, True], [None, None, None]]
    null = no_change(matrix, rollouts=30, draws=500, replayed=every)
    assert (null.nbt_mean, null.nbt_sd, null.forgetting_mean, null.drops_mean) == (0, 0, 0, 0)
    assert null.redrawn_cells == 0
    some = [[None, False, True], [None, None, True], [None, None, None]]
    partly = no_change(matrix, rollouts=30, draws=2000, replayed=some)
    assert partly.redrawn_cells == 1 and 0 < partly.nbt_sd < no_change(matrix, 30, 2000).nbt_sd


def test_the_floor_falls_with_more_rollouts_and_a_seed_repeats_it() -> None:
    matrix = _matrix([0.9, 0.8, 0.7, 0.95])
    few, many = no_change(matrix, 30, 2000), no_change(matrix, 300, 2000)
    assert many.drops_mean < few.drops_mean / 2 and many.nbt_sd < few.nbt_sd / 2
    assert no_change(matrix, 30, 200, seed=5) == no_change(matrix, 30, 200, seed=5)


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="rollouts"):
        no_change(_matrix([0.5, 0.5]), rollouts=0)
    with pytest.raises(ValueError, match="two stages"):
        no_change([[0.5]], rollouts=30)
