"""The targets of the CW10 benchmark (issue 13) for CLARE against the baselines, checked on results
files (means over seeds, in percentage points):

- CLARE NBT <= 1 and forgetting (drops only) <= 2;
- CLARE FWT >= the per-task ceiling's FWT - 3 and >= SeqFFT's FWT - 5;
- CLARE AUC >= bounded-replay ER's AUC + 10 and >= full-replay ER's AUC;
- CLARE's parameters added per stage <= 3% of the base (the mean over its stages).

``python -m clare.bench.targets RESULTS.json...`` prints each target with its margin as JSON. The NBT
and forgetting targets also carry ``noise``: what a CLARE that forgot nothing would show on the same
tasks with the same rollouts (``clare.bench.noise``), as the mean over CLARE's seeds and the standard
deviation of that mean, so a miss can be read against the floor the evaluation sets.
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
    """The mean over ``summary``'s runs of ``metric`` (nbt or forgetting) under the no-change null, and
    the standard deviation of that mean over seeds, in percentage points; None without rollouts."""
    if summary is None or any(not run.rollouts or run.stages < 2 for run in summary.runs):
        return None
    nulls = [no_change(run.matrix, int(run.rollouts)) for run in summary.runs]
    means = [getattr(null, f"{metric}_mean") for null in nulls]
    sds = [getattr(null, f"{metric}_sd") for null in nulls]
    return {
        "no_change_mean": 100 * float(np.mean(means)),
        "no_change_sd": 100 * float(np.sqrt(np.mean(np.square(sds))) / np.sqrt(len(nulls))),
        "runs": len(nulls),
        "rollouts": int(np.mean([null.rollouts for null in nulls])),
    }


def check_targets(summaries: list[MethodSummary]) -> list[Target]:
    by_method = {summary.method: summary for summary in summaries}
    clare = lambda metric: _mean(by_method, "clare", metric)  # noqa: E731
    noise = lambda metric: no_change_noise(by_method.get("clare"), metric)  # noqa: E731
    return [
        replace(_at_most("CLARE NBT <= 1", clare("nbt"), 1.0), noise=noise("nbt")),
        replace(
            _at_most("CLARE forgetting (drops only) <= 2", clare("forgetting"), 2.0),
            noise=noise("forgetting"),
        ),
        _at_least(
            "CLARE FWT >= per-task ceiling FWT - 3",
            clare("fwt"),
            _offset(_mean(by_method, "per_task_ft", "fwt"), -3),
        ),
        _at_least(
            "CLARE FWT >= SeqFFT FWT - 5", clare("fwt"), _offset(_mean(by_method, "seqfft", "fwt"), -5)
        ),
        _at_least(
            "CLARE AUC >= bounded-replay ER AUC + 10",
            clare("auc"),
            _offset(_mean(by_method, "er_bounded", "auc"), 10),
        ),
        _at_least("CLARE AUC >= full-replay ER AUC", clare("auc"), _mean(by_method, "er", "auc")),
        _at_most(
            "CLARE parameters added per stage <= 3% of the base", _added_percent(by_method.get("clare")), 3.0
        ),
    ]


def main(paths: list[str]) -> int:
    try:
        summaries = summarize([load_result(Path(path)) for path in paths])
    except ReportError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(json.dumps([asdict(target) for target in check_targets(summaries)], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
