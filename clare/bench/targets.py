"""The issue's targets for CLARE against the baselines, from the paper's relative results, checked on
results files (means over seeds, in percentage points):

- CLARE NBT <= 2;
- CLARE AUC >= ER AUC + 10;
- CLARE FWT >= SeqFFT FWT - 5.

``python -m clare.bench.targets RESULTS.json...`` prints each target with its margin as JSON.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

from clare.bench.report import MethodSummary, ReportError, load_result, summarize


@dataclass(frozen=True)
class Target:
    name: str
    value: float | None  # CLARE's metric, percentage points
    bound: float | None  # what it must reach (NBT: at most; AUC, FWT: at least)
    met: bool | None  # None when a method the target needs was not run
    margin: float | None  # how far inside (positive) or outside (negative) the bound


def _mean(summaries: dict[str, MethodSummary], method: str, metric: str) -> float | None:
    summary = summaries.get(method)
    return None if summary is None else 100.0 * summary.stat(metric)[0]


def _at_least(name: str, value: float | None, bound: float | None) -> Target:
    if value is None or bound is None:
        return Target(name, value, bound, None, None)
    return Target(name, value, bound, value >= bound, value - bound)


def check_targets(summaries: list[MethodSummary]) -> list[Target]:
    by_method = {summary.method: summary for summary in summaries}
    nbt = _mean(by_method, "clare", "nbt")
    er_auc, fft_fwt = _mean(by_method, "er", "auc"), _mean(by_method, "seqfft", "fwt")
    return [
        Target(
            "CLARE NBT <= 2",
            nbt,
            2.0,
            None if nbt is None else nbt <= 2.0,
            None if nbt is None else 2.0 - nbt,
        ),
        _at_least(
            "CLARE AUC >= ER AUC + 10",
            _mean(by_method, "clare", "auc"),
            None if er_auc is None else er_auc + 10,
        ),
        _at_least(
            "CLARE FWT >= SeqFFT FWT - 5",
            _mean(by_method, "clare", "fwt"),
            None if fft_fwt is None else fft_fwt - 5,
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
