"""The targets of the continual-learning benchmarks for CLARE against the baselines, checked on
results files (means over seeds, in percentage points).

Twins (issue 24, the same-scene twins with the goal hidden):

- CLARE NBT <= 1 and (standard) forgetting <= 2;
- CLARE AUC >= AUC of ER with 1 demonstration per earlier task + 10, and >= ER as the paper runs it;
- CLARE FWT >= the per-task reference's FWT - 3;
- CLARE's parameters added per stage <= 3% of the base; its routing accuracy >= 90%.

CW10 (issue 13): CLARE NBT <= 1 and drops <= 2; FWT >= the per-task reference's - 3 and >= SeqFFT's - 5;
AUC >= ER with 5 demonstrations per earlier task + 10 and >= full ER; <= 3% of the base per stage.

The suite follows the CLARE runs' sequence (``twins`` or not), or ``--suite``. ``python -m
clare.bench.targets [--suite twins|cw10] RESULTS.json...`` prints each target with its margin as JSON.
The NBT, forgetting and drops targets also carry ``noise``: what a CLARE that forgot nothing would
show on the same tasks with the same rollouts (``clare.bench.noise``; cells its paired evaluation
replayed exactly add none), as the mean over CLARE's seeds and the standard deviation of that mean.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from clare.bench.noise import no_change
from clare.bench.report import MethodSummary, ReportError, load_result, summarize


@dataclass(frozen=True)
class Target:
    name: str
    value: float | None  # CLARE's figure (percentage points, or % of the base)
    bound: float | None  # what it must reach (an upper bound for NBT, forgetting and size)
    met: bool | None  # None when a method the target needs was not run
    margin: float | None  # how far inside (positive) or outside (negative) the bound
    noise: dict[str, float] | None = None  # the no-change null of the metric (percentage points)


def _mean(summaries: dict[str, MethodSummary], method: str, metric: str) -> float | None:
    summary = summaries.get(method)
    if summary is None:
        return None
    value = summary.stat(metric)[0]
    return None if np.isnan(value) else 100.0 * value


def _at_least(name: str, value: float | None, bound: float | None) -> Target:
    if value is None or bound is None:
        return Target(name, value, bound, None, None)
    return Target(name, value, bound, value >= bound, value - bound)


def _at_most(name: str, value: float | None, bound: float) -> Target:
    if value is None:
        return Target(name, None, bound, None, None)
    return Target(name, value, bound, value <= bound, bound - value)


def _added_percent(summary: MethodSummary | None) -> float | None:
    if summary is None:
        return None
    return float(
        np.mean([100 * np.mean(run.params_added_per_stage) / run.params_base for run in summary.runs])
    )


def _offset(value: float | None, delta: float) -> float | None:
    return None if value is None else value + delta


def no_change_noise(summary: MethodSummary | None, metric: str) -> dict[str, float] | None:
    """The mean over ``summary``'s runs of ``metric`` (nbt, forgetting or drops) under the no-change
    null, and the standard deviation of that mean over seeds, in percentage points; None without
    rollouts."""
    if summary is None or any(not run.rollouts or run.stages < 2 for run in summary.runs):
        return None
    nulls = [no_change(run.matrix, int(run.rollouts), replayed=run.replayed) for run in summary.runs]
    means = [getattr(null, f"{metric}_mean") for null in nulls]
    sds = [getattr(null, f"{metric}_sd") for null in nulls]
    return {
        "no_change_mean": 100 * float(np.mean(means)),
        "no_change_sd": 100 * float(np.sqrt(np.mean(np.square(sds))) / np.sqrt(len(nulls))),
        "runs": len(nulls),
        "rollouts": int(np.mean([null.rollouts for null in nulls])),
        "redrawn_cells": int(np.mean([null.redrawn_cells for null in nulls])),
    }


def _suite(summaries: list[MethodSummary]) -> str:
    clare = next((s for s in summaries if s.method == "clare"), None)
    config = clare.runs[0].config if clare is not None else None
    return "twins" if isinstance(config, dict) and config.get("sequence") == "twins" else "cw10"


def check_targets(summaries: list[MethodSummary], suite: str | None = None) -> list[Target]:
    """The targets of ``suite`` (twins or cw10; by default that of the CLARE runs' sequence)."""
    suite = suite or _suite(summaries)
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; choose one of {', '.join(SUITES)}")
    return SUITES[suite](summaries)


def _drop_at_most(by_method: dict[str, MethodSummary], name: str, metric: str, bound: float) -> Target:
    """CLARE's ``metric`` (nbt, forgetting or drops) at most ``bound``, with its no-change noise."""
    target = _at_most(name, _mean(by_method, "clare", metric), bound)
    return replace(target, noise=no_change_noise(by_method.get("clare"), metric))


def _clare_versus(
    by_method: dict[str, MethodSummary], name: str, metric: str, method: str, delta: float
) -> Target:
    """CLARE's ``metric`` at least ``method``'s plus ``delta`` (points)."""
    bound = _mean(by_method, method, metric)
    return _at_least(name, _mean(by_method, "clare", metric), _offset(bound, delta) if delta else bound)


def _parameters(by_method: dict[str, MethodSummary]) -> Target:
    return _at_most(
        "CLARE parameters added per stage <= 3% of the base", _added_percent(by_method.get("clare")), 3.0
    )


def _twins(summaries: list[MethodSummary]) -> list[Target]:
    by_method = {summary.method: summary for summary in summaries}
    return [
        _drop_at_most(by_method, "CLARE NBT <= 1", "nbt", 1.0),
        _drop_at_most(by_method, "CLARE forgetting <= 2", "forgetting", 2.0),
        _clare_versus(
            by_method,
            "CLARE AUC >= AUC of ER with 1 demonstration per earlier task + 10",
            "auc",
            "er_bounded_1",
            10,
        ),
        _clare_versus(by_method, "CLARE AUC >= AUC of ER as the paper runs it", "auc", "er", 0),
        _clare_versus(by_method, "CLARE FWT >= per-task reference FWT - 3", "fwt", "per_task_ref", -3),
        _parameters(by_method),
        _at_least("CLARE routing accuracy >= 90%", _mean(by_method, "clare", "routing_accuracy"), 90.0),
    ]


def _cw10(summaries: list[MethodSummary]) -> list[Target]:
    by_method = {summary.method: summary for summary in summaries}
    return [
        _drop_at_most(by_method, "CLARE NBT <= 1", "nbt", 1.0),
        _drop_at_most(by_method, "CLARE drops (NBT, drops only) <= 2", "drops", 2.0),
        _clare_versus(by_method, "CLARE FWT >= per-task reference FWT - 3", "fwt", "per_task_ref", -3),
        _clare_versus(by_method, "CLARE FWT >= SeqFFT FWT - 5", "fwt", "seqfft", -5),
        _clare_versus(by_method, "CLARE AUC >= bounded-replay ER AUC + 10", "auc", "er_bounded_5", 10),
        _clare_versus(by_method, "CLARE AUC >= full-replay ER AUC", "auc", "er", 0),
        _parameters(by_method),
    ]


SUITES = {"twins": _twins, "cw10": _cw10}


def main(argv: list[str]) -> int:
    suite = None
    if argv[:1] == ["--suite"]:
        if len(argv) < 2:
            print("error: --suite needs a name (twins or cw10)", file=sys.stderr)
            return 1
        suite, argv = argv[1], argv[2:]
    try:
        summaries = summarize([load_result(Path(path)) for path in argv])
        targets = check_targets(summaries, suite)
    except (ReportError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(json.dumps([asdict(target) for target in targets], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
