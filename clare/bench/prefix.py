"""The first k stages of a results file, as the results file of that shorter sequence.

Stage m of a run depends only on stages 1..m (fixed seeds, fixed evaluation seeds), so the prefix of a
longer run is what ``clare bench run --stages k`` computes; this lets runs of different lengths be
reported on their common stages. ``python -m clare.bench.prefix IN.json K OUT.json``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from clare.bench.metrics import all_metrics, compute
from clare.bench.report import ReportError, load_result
from clare.bench.runner import oracle_matrix, write_results

PER_STAGE = (
    "params_added_per_stage",
    "wall_time_per_stage",
    "train_time_per_stage",
    "eval_time_per_stage",
    "routing_accuracy_per_stage",
    "routing_counts_per_stage",
    "stages",
)


def prefix_results(results: dict[str, Any], k: int) -> dict[str, Any]:
    """``results`` cut to its first ``k`` tasks and stages, metrics recomputed.

    Routing accuracy is recomputed from per-stage counts; files written before counts were stored
    get the mean of the per-stage accuracies, and ``routing_accuracy_basis`` says so.
    """
    stages = len(results["tasks"])
    if not 1 <= k <= stages:
        raise ValueError(f"k must be in [1, {stages}] for a run of {stages} stages, got {k}")
    matrix = [row[:k] for row in results["matrix"][:k]]
    cells = {
        name: [row[:k] for row in results[name][:k]]
        for name in ("rollouts_matrix", "routing_changed", "episodes_replayed")
        if results.get(name) is not None
    }
    current_only = results.get("auc") is None and results.get("nbt") is None and k > 1
    diagonal = [row[n] for n, row in enumerate(matrix)]
    metrics = (
        {"fwt": sum(diagonal) / k}  # evaluated on the current task only: forward transfer alone
        if current_only
        else all_metrics(matrix, cells.get("routing_changed"))
    )
    if "forgetting" not in results:  # files older than the standard forgetting carry the paper's three
        metrics = compute(matrix).to_dict()
    cut = {**results, "tasks": results["tasks"][:k], "matrix": matrix, **cells, **metrics}
    for name in ("zero_shot", "zero_shot_episode_digest"):
        if results.get(name):
            cut[name] = {task: results[name][task] for task in cut["tasks"]}
    cut.update({name: results[name][:k] for name in PER_STAGE if name in results})
    if results.get("machine_changed_at_stages") is not None:
        cut["machine_changed_at_stages"] = [m for m in results["machine_changed_at_stages"] if m <= k]
    cut["complete"] = k == stages and results.get("complete", True)
    cut["prefix_of"] = {"stages": stages, "tasks": results["tasks"]}
    cut.pop("oracle_matrix", None)
    cut.pop("oracle_metrics", None)
    oracle = oracle_matrix(cut["tasks"], cut.get("stages", []))
    if oracle is not None:
        cut.update({"oracle_matrix": oracle, "oracle_metrics": compute(oracle).to_dict()})
    if results.get("routing_accuracy") is not None:
        counts = [c for c in cut.get("routing_counts_per_stage", []) if c]
        if counts:
            cut["routing_accuracy"] = sum(c for c, _ in counts) / sum(t for _, t in counts)
        else:
            values = [v for v in cut["routing_accuracy_per_stage"] if v is not None]
            cut["routing_accuracy"] = sum(values) / len(values)
            cut["routing_accuracy_basis"] = "mean of the per-stage accuracies"
    return cut


def main(argv: list[str]) -> int:
    if len(argv) != 3 or not argv[1].isdigit():
        print("usage: python -m clare.bench.prefix IN.json K OUT.json", file=sys.stderr)
        return 2
    source, k, out = Path(argv[0]), int(argv[1]), Path(argv[2])
    try:
        load_result(source)
        cut = prefix_results(json.loads(source.read_text()), k)
    except (ReportError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    write_results(cut, out)
    print(str(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
