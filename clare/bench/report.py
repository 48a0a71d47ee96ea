"""Benchmark reports: results files of several methods and seeds -> a Table II-style Markdown table
(mean ± standard error over seeds), per-task tables that set the methods side by side on each task's
terms of FWT and AUC and its final score, and PNG plots of the success matrices, per-task success
over stages, and parameters over stages.

A results file is the JSON that one benchmark run writes: ``method`` (and ``label``, how reports name
it), ``config``, ``seed``, ``tasks``, ``matrix`` (r[n][m] in [0, 1]: row = task n, column = stage m,
null where m < n), ``auc``, ``fwt``, ``nbt`` (same units as the matrix), optionally
``routing_accuracy``, ``resumed_at_stages``, the stage-0 ``zero_shot`` row and the routing split of
NBT ``nbt_by_routing``, and ``params_base``, ``params_added_per_stage``, ``wall_time_per_stage``
(seconds). A method evaluated on its current task only (the per-task reference) has only the diagonal
of its matrix and null ``auc`` and ``nbt``. Where the last entry of ``stages`` has
``routing_accuracy_per_layer`` (CLARE), the report also tabulates which layers misroute. Forgetting
(the standard measure) and drops (NBT counting drops only) are recomputed from the matrix, so files
written before either was recorded report them alike.

Every method's error bar is one kind, the standard error over its seeds (sample std / sqrt(k)); a
method run with one seed has none. The binomial error of the rollouts, carried through each metric's
formula (cells independent), is shown apart.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from clare.bench.labels import method_label
from clare.bench.metrics import MatrixError, compute, drops, forgetting, validate_matrix

REPORT_NAME = "report.md"
PLOT_NAMES = ("success_matrix.png", "success_over_stages.png", "parameters.png")
METRIC_TOLERANCE = 1e-6


class ReportError(ValueError):
    """A results file that cannot be reported, with the file and field named."""


@dataclass
class RunResult:
    """One benchmark run: one method, one seed, one task sequence."""

    method: str
    seed: int
    tasks: list[str]
    matrix: list[list[float | None]]
    auc: float | None
    fwt: float
    nbt: float | None
    params_base: int
    params_added_per_stage: list[int]
    wall_time_per_stage: list[float]
    config: Any = None
    routing_accuracy: float | None = None
    routing_per_layer: dict[str, float] | None = None  # after the last stage, over all tasks seen
    source: str = ""
    forgetting: float | None = None  # the standard measure: best earlier minus final, per task
    drops: float | None = None  # NBT counting drops only
    rollouts: int | None = None  # per task and stage
    resumed_at: list[int] = field(default_factory=list)
    current_only: bool = False  # evaluated on the stage's own task only (the per-task reference)
    zero_shot: dict[str, float] | None = None  # stage 0: the base on every task
    zero_shot_digest: dict[str, str] | None = None
    nbt_by_routing: dict[str, float] | None = None  # CLARE: NBT from routing changes and the rest
    paired: bool = False
    replayed: list[list[bool | None]] | None = None  # cells whose episodes were the previous stage's
    zero_shot_machine: str | None = None  # the kind of CPU that ran stage 0 (clare.bench.machine's key)
    machine_changed_at: list[int] | None = None  # stages run on another kind of CPU than the one before

    @property
    def zero_shot_mean(self) -> float | None:
        """The base's mean success over the sequence's tasks (the zero-shot FWT)."""
        if not self.zero_shot:
            return None
        return float(np.mean([self.zero_shot[task] for task in self.tasks]))

    @property
    def fwt_gain(self) -> float | None:
        """FWT above what the base already does on the same tasks."""
        base = self.zero_shot_mean
        return None if base is None else self.fwt - base

    @property
    def nbt_routing(self) -> float | None:
        return None if self.nbt_by_routing is None else self.nbt_by_routing["routing_changed"]

    @property
    def nbt_rest(self) -> float | None:
        return None if self.nbt_by_routing is None else self.nbt_by_routing["routing_unchanged"]

    @property
    def stages(self) -> int:
        return len(self.tasks)

    def binomial_se(self, name: str) -> float:
        """The standard error of metric ``name`` from the rollouts alone (cells independent)."""
        if not self.rollouts:
            return math.nan
        k, n = self.stages, self.rollouts
        weights = np.zeros((k, k))
        for row in range(k):
            later = k - row
            if name == "fwt":
                weights[row, row] = 1 / k
            elif name == "auc":
                weights[row, row:] = 1 / (k * later)
            elif name in ("nbt", "drops") and row < k - 1:
                weights[row, row] = 1 / (k - 1)
                weights[row, row + 1 :] = -1 / ((k - 1) * (later - 1))
        cells = np.array([[math.nan if v is None else v for v in r] for r in self.matrix])
        variance = np.nan_to_num(cells * (1 - cells) / n)
        return float(np.sqrt((weights**2 * variance).sum()))


@dataclass
class MethodSummary:
    """All seeds of one method on one task sequence."""

    method: str
    runs: list[RunResult] = field(default_factory=list)

    def stat(self, name: str) -> tuple[float, float]:
        values = [getattr(run, name) for run in self.runs]
        if any(value is None for value in values):
            return math.nan, math.nan
        return float(np.mean(values)), float(np.std(values))

    def se(self, name: str) -> tuple[float, float]:
        """Mean and standard error over seeds (sample std / sqrt(k)); NaN error for one seed."""
        values = [getattr(run, name) for run in self.runs]
        if any(value is None for value in values):
            return math.nan, math.nan
        if len(values) < 2:
            return float(values[0]), math.nan
        return float(np.mean(values)), float(np.std(values, ddof=1) / math.sqrt(len(values)))

    def binomial(self, name: str) -> float:
        """The binomial standard error of the seed mean of ``name``, from the rollouts alone."""
        errors = [run.binomial_se(name) for run in self.runs]
        return float(np.sqrt(np.sum(np.square(errors))) / len(errors))

    def cell_binomial(self) -> float:
        """The mean over evaluated cells and runs of a cell's binomial standard error."""
        errors = []
        for run in self.runs:
            if not run.rollouts:
                return math.nan
            cells = [v for row in run.matrix for v in row if v is not None]
            errors += [math.sqrt(v * (1 - v) / run.rollouts) for v in cells]
        return float(np.mean(errors)) if errors else math.nan

    def mean_matrix(self) -> np.ndarray:
        """(tasks, stages) mean over seeds; NaN where a task is not learned yet."""
        stacked = np.array(
            [[[math.nan if v is None else v for v in row] for row in r.matrix] for r in self.runs]
        )
        return stacked.mean(axis=0)

    def std_matrix(self) -> np.ndarray:
        stacked = np.array(
            [[[math.nan if v is None else v for v in row] for row in r.matrix] for r in self.runs]
        )
        return stacked.std(axis=0)

    def parameters(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std over seeds of the total parameter count after each stage."""
        totals = np.array(
            [r.params_base + np.cumsum(r.params_added_per_stage) for r in self.runs], dtype=np.float64
        )
        return totals.mean(axis=0), totals.std(axis=0)


def load_result(path: Path) -> RunResult:
    """Read and check one results file; ReportError names the file and the problem."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ReportError(f"{path}: no such results file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ReportError(f"{path}: not readable JSON ({error})") from None
    return parse_result(data, str(path))


def parse_result(data: Any, source: str = "results") -> RunResult:
    if not isinstance(data, dict):
        raise ReportError(f"{source}: a results file must hold a JSON object")
    required = (
        "method",
        "seed",
        "tasks",
        "matrix",
        "auc",
        "fwt",
        "nbt",
        "params_base",
        "params_added_per_stage",
    )
    missing = [name for name in (*required, "wall_time_per_stage") if name not in data]
    if missing:
        raise ReportError(f"{source}: missing field(s) {', '.join(missing)}")
    method, tasks = data["method"], data["tasks"]
    if not isinstance(method, str) or not method:
        raise ReportError(f"{source}: 'method' must be a non-empty string")
    if not isinstance(tasks, list) or not tasks or not all(isinstance(t, str) for t in tasks):
        raise ReportError(f"{source}: 'tasks' must be a non-empty list of task names")
    current_only = _current_only(data["matrix"])
    try:
        matrix = validate_matrix(_filled(data["matrix"]) if current_only else data["matrix"])
    except MatrixError as error:
        raise ReportError(f"{source}: matrix: {error}") from None
    if current_only:
        matrix = [[v if m == n else None for m, v in enumerate(row)] for n, row in enumerate(matrix)]
    if len(matrix) != len(tasks):
        raise ReportError(f"{source}: the matrix has {len(matrix)} rows for {len(tasks)} tasks")
    if any(v is not None and not 0.0 <= v <= 1.0 for row in matrix for v in row):
        raise ReportError(f"{source}: matrix entries must be success rates in [0, 1]")
    diagonal = [row[n] for n, row in enumerate(matrix)]
    recomputed = (
        {"auc": None, "fwt": sum(diagonal) / len(diagonal), "nbt": None}  # type: ignore[arg-type]
        if current_only
        else compute(matrix).to_dict()
    )
    for name in ("auc", "fwt", "nbt"):
        value, expected = data[name], recomputed[name]
        if expected is None:
            if value is not None:
                raise ReportError(
                    f"{source}: '{name}' must be null "
                    "(one stage, or a run evaluated on its current task only)"
                )
            continue
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ReportError(f"{source}: '{name}' must be a number")
        if abs(value - expected) > METRIC_TOLERANCE:
            raise ReportError(f"{source}: recorded {name} {value} does not match its matrix ({expected:.6f})")
    stages = len(tasks)
    added = _numbers(
        data["params_added_per_stage"], stages, f"{source}: params_added_per_stage", integer=True
    )
    wall = _numbers(data["wall_time_per_stage"], stages, f"{source}: wall_time_per_stage", integer=False)
    if not isinstance(data["params_base"], int) or data["params_base"] < 0:
        raise ReportError(f"{source}: 'params_base' must be a non-negative integer")
    routing = data.get("routing_accuracy")
    if routing is not None and (not isinstance(routing, int | float) or not 0.0 <= routing <= 1.0):
        raise ReportError(f"{source}: 'routing_accuracy' must be null or a number in [0, 1]")
    if not isinstance(data["seed"], int):
        raise ReportError(f"{source}: 'seed' must be an integer")
    per_layer = _routing_per_layer(data.get("stages"), source)
    zero_shot = data.get("zero_shot") or None
    if zero_shot is not None and (
        not isinstance(zero_shot, dict)
        or not set(tasks) <= set(zero_shot)
        or not all(isinstance(v, int | float) and 0.0 <= v <= 1.0 for v in zero_shot.values())
    ):
        raise ReportError(f"{source}: 'zero_shot' must map every task of the sequence to a rate in [0, 1]")
    return RunResult(
        method=_label(data.get("label") or _legacy_label(method, data.get("config")), data.get("config")),
        seed=data["seed"],
        tasks=list(tasks),
        matrix=matrix,
        auc=None if data["auc"] is None else float(data["auc"]),
        fwt=float(data["fwt"]),
        nbt=None if data["nbt"] is None else float(data["nbt"]),
        params_base=data["params_base"],
        params_added_per_stage=[int(v) for v in added],
        wall_time_per_stage=[float(v) for v in wall],
        config=data.get("config"),
        routing_accuracy=None if routing is None else float(routing),
        routing_per_layer=per_layer,
        source=source,
        forgetting=None if current_only or len(matrix) < 2 else forgetting(matrix),
        drops=None if current_only or len(matrix) < 2 else drops(matrix),
        rollouts=_rollouts(data),
        resumed_at=[int(k) for k in data.get("resumed_at_stages") or []],
        current_only=current_only,
        zero_shot=None if zero_shot is None else {k: float(v) for k, v in zero_shot.items()},
        zero_shot_digest=data.get("zero_shot_episode_digest") or None,
        nbt_by_routing=data.get("nbt_by_routing"),
        paired=bool(data.get("paired", False)),
        replayed=data.get("episodes_replayed") or _replayed(data.get("stages"), list(tasks)),
        zero_shot_machine=(data.get("zero_shot_machine") or {}).get("key"),
        machine_changed_at=data.get("machine_changed_at_stages"),
    )


def _replayed(stages: Any, tasks: list[str]) -> list[list[bool | None]] | None:
    """Which cells replayed the previous stage's episodes, from the stages' episode digests (files
    written before ``episodes_replayed`` was recorded carry the digests alone)."""
    if not isinstance(stages, list) or len(stages) != len(tasks):
        return None
    digests = [stage.get("episode_digest") if isinstance(stage, dict) else None for stage in stages]
    if any(not isinstance(d, dict) for d in digests):
        return None
    k = len(tasks)
    same: list[list[bool | None]] = [[None] * k for _ in range(k)]
    for n, task in enumerate(tasks):
        for m in range(n + 1, k):
            before, after = digests[m - 1].get(task), digests[m].get(task)
            same[n][m] = None if before is None or after is None else before == after
    return same


def _legacy_label(method: str, config: Any) -> str:
    """How a results file without a ``label`` (older runs) names its method today."""
    episodes = config.get("replay_episodes") if isinstance(config, dict) else None
    return method_label(method, episodes)


def _label(method: str, config: Any) -> str:
    """The method's name, with the CLARE configuration a run changed (an ablation row) beside it."""
    overrides = config.get("clare") if isinstance(config, dict) else None
    if not overrides:
        return method
    changed = ", ".join(f"{k}={json.dumps(v, sort_keys=True)}" for k, v in sorted(overrides.items()))
    return f"{method} ({changed})"


def _current_only(matrix: Any) -> bool:
    """A square matrix whose only numbers are on its diagonal (more than one stage)."""
    if not isinstance(matrix, list) or len(matrix) < 2 or not all(isinstance(r, list) for r in matrix):
        return False
    return all(
        (value is not None) == (m == n)
        for n, row in enumerate(matrix)
        for m, value in enumerate(row)
        if m >= n
    )


def _filled(matrix: list[list[Any]]) -> list[list[Any]]:
    """The diagonal copied rightwards, so the usual checks apply to a current-task-only matrix."""
    return [[row[n] if m > n else value for m, value in enumerate(row)] for n, row in enumerate(matrix)]


def _rollouts(data: dict[str, Any]) -> int | None:
    config = data.get("config")
    value = config.get("rollouts") if isinstance(config, dict) else None
    return int(value) if isinstance(value, int) and value > 0 else None


def _routing_per_layer(stages: Any, source: str) -> dict[str, float] | None:
    if not isinstance(stages, list) or not stages or not isinstance(stages[-1], dict):
        return None
    per_layer = stages[-1].get("routing_accuracy_per_layer")
    if per_layer is None:
        return None
    if not isinstance(per_layer, dict) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and 0.0 <= v <= 1.0 for v in per_layer.values()
    ):
        raise ReportError(f"{source}: 'routing_accuracy_per_layer' must map layer names to numbers in [0, 1]")
    return {str(name): float(v) for name, v in per_layer.items()}


def _numbers(values: Any, length: int, where: str, integer: bool) -> list[float]:
    kind = int if integer else int | float
    if not isinstance(values, list) or len(values) != length:
        raise ReportError(f"{where} must be a list with one entry per stage ({length})")
    if not all(isinstance(v, kind) and not isinstance(v, bool) and v >= 0 for v in values):
        raise ReportError(f"{where} must hold non-negative {'integers' if integer else 'numbers'}")
    return list(values)


def summarize(runs: Sequence[RunResult]) -> list[MethodSummary]:
    """Runs grouped by method, in first-seen order; all must share one task sequence, seeds unique."""
    if not runs:
        raise ReportError("no results to report")
    tasks = runs[0].tasks
    groups: dict[str, MethodSummary] = {}
    for run in runs:
        if run.tasks != tasks:
            raise ReportError(
                f"{run.source}: task sequence {run.tasks} differs from {runs[0].source}'s {tasks}"
            )
        group = groups.setdefault(run.method, MethodSummary(run.method))
        if any(other.seed == run.seed for other in group.runs):
            raise ReportError(f"{run.source}: a second {run.method} run with seed {run.seed}")
        group.runs.append(run)
    return list(groups.values())


def _pm(mean: float, std: float, scale: float = 100.0, digits: int = 1) -> str:
    if math.isnan(mean):
        return "NA"
    if math.isnan(std):  # one run without rollout counts: no error to show
        return f"{mean * scale:.{digits}f}"
    return f"{mean * scale:.{digits}f} ± {std * scale:.{digits}f}"


def markdown(summaries: Sequence[MethodSummary], plots: Sequence[str] = PLOT_NAMES) -> str:
    """The report: Table II's columns per method, the zero-shot row, each method's mean success matrix."""
    tasks = summaries[0].runs[0].tasks
    lines = [
        "# Continual-learning benchmark",
        "",
        f"Sequence ({len(tasks)} tasks, learned in this order): {', '.join(tasks)}.",
        "",
        "Mean ± standard error over seeds (sample std / sqrt(seeds); none for a single seed), success",
        "rates in %. AUC and FWT: higher is better. NBT (the paper's negative backward transfer, not",
        "clipped at zero), forgetting (per task, its best score before the last stage minus its final",
        "score) and drops (NBT counting drops only): lower is better. FWT − zero-shot is FWT above what the",
        "base already scores on the same tasks (the stage-0 row). A method evaluated on its current task",
        "only (the per-task reference) has FWT only.",
        "",
        "| Method | Seeds | AUC ↑ | FWT ↑ | FWT − zero-shot | NBT ↓ | Forgetting ↓ | Drops ↓ | Routing acc. "
        "| Added / stage (% of base) | Time / stage (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for summary in summaries:
        added = [100 * float(np.mean(run.params_added_per_stage)) / run.params_base for run in summary.runs]
        wall = [float(np.mean(run.wall_time_per_stage)) for run in summary.runs]
        cells = [
            summary.method,
            ", ".join(str(run.seed) for run in summary.runs),
            _pm(*summary.se("auc")),
            _pm(*summary.se("fwt")),
            _pm(*summary.se("fwt_gain")),
            _pm(*summary.se("nbt")),
            _pm(*summary.se("forgetting")),
            _pm(*summary.se("drops")),
            _pm(*summary.se("routing_accuracy")),
            _pm(*_mean_se(added), scale=1.0, digits=2),
            _pm(*_mean_se(wall), scale=1.0, digits=0),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += _binomial_table(summaries)
    lines += _zero_shot_table(summaries)
    for which in PerTask:
        lines += _per_task_table(summaries, which)
    lines += _routing_split_table(summaries)
    for summary in summaries:
        mean = summary.mean_matrix()
        lines += [
            "",
            f"## {summary.method}: success per task (row) after each stage (column), %",
            "",
            "| Task | " + " | ".join(str(m + 1) for m in range(len(tasks))) + " |",
            "|---|" + "---|" * len(tasks),
        ]
        for n, task in enumerate(tasks):
            cells = ["–" if math.isnan(v) else f"{100 * v:.0f}" for v in mean[n]]
            lines.append(f"| {n + 1}. {task} | " + " | ".join(cells) + " |")
    for summary in summaries:
        lines += _routing_table(summary)
    lines += ["", "## Plots", ""]
    lines += [f"![{Path(name).stem}]({name})" for name in plots]
    lines += [
        "",
        "## Runs",
        "",
        "| Method | Seed | Results file | Rollouts per cell | Paired | Resumed at stage | Total time (min) |",
        "|---|---|---|---|---|---|---|",
    ]
    for summary in summaries:
        for run in summary.runs:
            minutes = sum(run.wall_time_per_stage) / 60
            resumed = ", ".join(str(k) for k in run.resumed_at) or "no (one sitting)"
            lines.append(
                f"| {summary.method} | {run.seed} | {Path(run.source).name} | {run.rollouts or 'NA'} "
                f"| {'yes' if run.paired else 'no'} | {resumed} | {minutes:.1f} |"
            )
    for summary in summaries:
        configs = {json.dumps(run.config, sort_keys=True) for run in summary.runs}
        lines += [
            "",
            f"Configuration of {summary.method}" + (" (differs between seeds)" if len(configs) > 1 else ""),
        ]
        lines += ["", "```json", *sorted(configs), "```"]
    return "\n".join(lines) + "\n"


def _mean_se(values: Sequence[float]) -> tuple[float, float]:
    if len(values) < 2:
        return float(values[0]), math.nan
    return float(np.mean(values)), float(np.std(values, ddof=1) / math.sqrt(len(values)))


def _binomial_table(summaries: Sequence[MethodSummary]) -> list[str]:
    """The rollouts' own binomial error: per cell, and carried through each metric of the seed mean."""
    lines = [
        "",
        "## Binomial error of the rollouts alone, percentage points",
        "",
        "A cell's binomial standard error sqrt(p(1-p)/rollouts), averaged over cells, and each metric's",
        "binomial error carried through its formula with cells taken as independent, for the mean over",
        "the method's seeds. Under paired evaluation a cell whose episodes replayed the previous stage's",
        "exactly is not an independent draw, so these overstate the noise of such a method's NBT.",
        "",
        "| Method | Cell | AUC | FWT | NBT | Drops |",
        "|---|---|---|---|---|---|",
    ]
    for summary in summaries:
        current = any(run.current_only for run in summary.runs)
        cells = [summary.method, _number(summary.cell_binomial())]
        for name in ("auc", "fwt", "nbt", "drops"):
            cells.append("NA" if current and name != "fwt" else _number(summary.binomial(name)))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _number(value: float) -> str:
    return "NA" if math.isnan(value) else f"{100 * value:.1f}"


def _zero_shot_by_seed(summaries: Sequence[MethodSummary]) -> dict[int, list[RunResult]]:
    """The runs that record the stage-0 row, by seed, in report order."""
    by_seed: dict[int, list[RunResult]] = {}
    for summary in summaries:
        for run in summary.runs:
            if run.zero_shot:
                by_seed.setdefault(run.seed, []).append(run)
    return by_seed


def _zero_shot_table(summaries: Sequence[MethodSummary]) -> list[str]:
    """The stage-0 row (the base on every task), per seed, and whether every method's runs of one seed
    saw the same stage-0 episodes: they must, under paired evaluation, on one kind of CPU. Where they
    differ, whether the success rates still agree and how many kinds of CPU the runs record."""
    by_seed = _zero_shot_by_seed(summaries)
    if not by_seed:
        return []
    tasks = summaries[0].runs[0].tasks
    lines = [
        "",
        "## Zero-shot: the base on every task before any stage (stage 0), %",
        "",
        "| Seed | " + " | ".join(tasks) + " | Mean | Same episodes in every run |",
        "|---|" + "---|" * (len(tasks) + 2),
    ]
    for seed, seeded in sorted(by_seed.items()):
        first = seeded[0]
        digests = {json.dumps(run.zero_shot_digest, sort_keys=True) for run in seeded}
        same = "yes" if len(digests) == 1 and first.zero_shot_digest else "NO"
        if same == "NO":
            rates = {json.dumps(run.zero_shot, sort_keys=True) for run in seeded}
            same += ", success rates equal" if len(rates) == 1 else ", success rates differ"
            machines = {run.zero_shot_machine for run in seeded}
            if None not in machines and len(machines) > 1:
                same += f", {len(machines)} kinds of CPU"
        values = " | ".join(f"{100 * first.zero_shot[task]:.0f}" for task in tasks)  # type: ignore[index]
        lines.append(
            f"| {seed} | {values} | {100 * (first.zero_shot_mean or 0):.1f} | {same} ({len(seeded)} runs) |"
        )
    return lines


class PerTask(Enum):
    """Which of a task's cells a per-task table shows; each table's mean over tasks is the metric named."""

    LEARNED = "just after learning it (the diagonal; the mean is FWT)"
    FROM_ITS_STAGE_ON = "mean from its stage on (the mean is AUC)"
    FINAL = "after the last stage"

    def cell(self, mean: np.ndarray, n: int) -> float:
        if self is PerTask.LEARNED:
            return float(mean[n, n])
        if self is PerTask.FROM_ITS_STAGE_ON:
            return float(np.mean(mean[n, n:]))
        return float(mean[n, -1])


def _per_task_table(summaries: Sequence[MethodSummary], which: PerTask) -> list[str]:
    """Each task's success beside every method's, mean over seeds, as ``which`` reads its row of the
    matrix; methods evaluated on their current task only appear in the ``LEARNED`` table alone. The
    zero-shot column is the base's, over the seeds that record it. A method's gap in FWT or AUC is
    then read task by task."""
    methods = [s for s in summaries if which is PerTask.LEARNED or not any(r.current_only for r in s.runs)]
    if not methods:
        return []
    tasks = summaries[0].runs[0].tasks
    first_of_seed = [seeded[0] for seeded in _zero_shot_by_seed(summaries).values()]
    heads = (["zero-shot"] if first_of_seed else []) + [s.method for s in methods]
    lines = [
        "",
        f"## Per task, {which.value}, mean over seeds, %",
        "",
        "| Task | " + " | ".join(heads) + " |",
        "|---|" + "---|" * len(heads),
    ]
    columns: list[list[float]] = []
    if first_of_seed:
        columns.append([float(np.mean([run.zero_shot[task] for run in first_of_seed])) for task in tasks])  # type: ignore[index]
    for summary in methods:
        mean = summary.mean_matrix()
        columns.append([which.cell(mean, n) for n in range(len(tasks))])
    for n, task in enumerate(tasks):
        lines.append(f"| {n + 1}. {task} | " + " | ".join(f"{100 * c[n]:.0f}" for c in columns) + " |")
    lines.append("| Mean | " + " | ".join(f"{100 * float(np.mean(c)):.1f}" for c in columns) + " |")
    return lines


def _routing_split_table(summaries: Sequence[MethodSummary]) -> list[str]:
    """NBT of methods with a router, split between the stages where a task's routing changed and the rest."""
    routed = [s for s in summaries if all(run.nbt_by_routing is not None for run in s.runs)]
    if not routed:
        return []
    lines = [
        "",
        "## NBT by cause: stages at which a task's routing changed, and the rest, percentage points",
        "",
        "A task whose every chunk routed as at the previous stage replays that stage's episodes exactly,",
        "so its change there is zero; all of NBT then comes from routing changes. That holds on one kind",
        "of CPU: a stage run on another kind than the stage before (a run resumed elsewhere) need not",
        "replay exactly (clare.bench.machine).",
        "",
        "| Method | NBT | from routing changes | the rest |",
        "|---|---|---|---|",
    ]
    for summary in routed:
        lines.append(
            f"| {summary.method} | {_pm(*summary.se('nbt'))} | {_pm(*summary.se('nbt_routing'))} "
            f"| {_pm(*summary.se('nbt_rest'))} |"
        )
    moved = [
        f"{summary.method} seed {run.seed} at stage{'s' if len(run.machine_changed_at) > 1 else ''} "
        + ", ".join(str(m) for m in run.machine_changed_at)
        for summary in routed
        for run in summary.runs
        if run.machine_changed_at
    ]
    if moved:
        lines += ["", f"Stages run on another kind of CPU than the stage before: {'; '.join(moved)}."]
    return lines


def _routing_table(summary: MethodSummary) -> list[str]:
    """Per layer, the share of the last stage's evaluated observations routed as the oracle would."""
    tables = [run.routing_per_layer for run in summary.runs]
    if any(table is None for table in tables):
        return []
    names = [name for name in tables[0] if all(name in table for table in tables)]
    lines = [
        "",
        f"## {summary.method}: routing accuracy per layer after the last stage, %",
        "",
        "| Layer | Routing acc. |",
        "|---|---|",
    ]
    for name in names:
        values = [table[name] for table in tables]
        lines.append(f"| {name} | {_pm(float(np.mean(values)), float(np.std(values)))} |")
    return lines


def plot_matrices(summaries: Sequence[MethodSummary], path: Path) -> None:
    import matplotlib.pyplot as plt

    tasks = summaries[0].runs[0].tasks
    size = len(tasks)
    cell = max(0.45, 4.0 / size)
    fig, axes = plt.subplots(
        1, len(summaries), figsize=(len(summaries) * (size * cell + 2.6), size * cell + 1.6), squeeze=False
    )
    image = None
    for ax, summary in zip(axes[0], summaries, strict=True):
        mean = summary.mean_matrix() * 100
        image = ax.imshow(np.ma.masked_invalid(mean), vmin=0, vmax=100, cmap="viridis")
        for n in range(size):
            for m in range(size):
                if not math.isnan(mean[n, m]):
                    color = "black" if mean[n, m] > 60 else "white"
                    ax.text(m, n, f"{mean[n, m]:.0f}", ha="center", va="center", fontsize=7, color=color)
        ax.set_title(f"{summary.method} ({len(summary.runs)} seeds)")
        ax.set_xticks(range(size), [str(m + 1) for m in range(size)])
        ax.set_yticks(range(size), tasks if ax is axes[0][0] else [""] * size)
        ax.set_xlabel("after stage")
    axes[0][0].set_ylabel("task")
    fig.colorbar(image, ax=axes[0].tolist(), label="success rate (%)", shrink=0.8)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def plot_over_stages(summaries: Sequence[MethodSummary], path: Path) -> None:
    import matplotlib.pyplot as plt

    tasks = summaries[0].runs[0].tasks
    size = len(tasks)
    columns = min(5, size)
    rows = math.ceil(size / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.0 * columns, 2.4 * rows), squeeze=False, sharey=True)
    stages = np.arange(1, size + 1)
    for n, task in enumerate(tasks):
        ax = axes[n // columns][n % columns]
        for summary in summaries:
            mean, std = summary.mean_matrix()[n] * 100, summary.std_matrix()[n] * 100
            (line,) = ax.plot(stages[n:], mean[n:], marker="o", markersize=3, label=summary.method)
            ax.fill_between(
                stages[n:], (mean - std)[n:], (mean + std)[n:], color=line.get_color(), alpha=0.15
            )
        ax.set_title(f"{n + 1}. {task}", fontsize=9)
        ax.set_xlim(0.5, size + 0.5)
        ax.set_ylim(-5, 105)
        ax.set_xticks(stages)
        ax.grid(alpha=0.3)
    for n in range(size, rows * columns):
        axes[n // columns][n % columns].axis("off")
    for row in axes:
        row[0].set_ylabel("success (%)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=len(summaries), bbox_to_anchor=(0.5, 1.02))
    fig.supxlabel("after stage")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def plot_parameters(summaries: Sequence[MethodSummary], path: Path) -> None:
    import matplotlib.pyplot as plt

    size = summaries[0].runs[0].stages
    stages = np.arange(0, size + 1)
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for summary in summaries:
        mean, std = summary.parameters()
        base = float(np.mean([run.params_base for run in summary.runs]))
        values = np.concatenate([[base], mean]) / 1e6
        spread = np.concatenate([[0.0], std]) / 1e6
        (line,) = ax.plot(stages, values, marker="o", markersize=3, label=summary.method)
        ax.fill_between(stages, values - spread, values + spread, color=line.get_color(), alpha=0.15)
    ax.set_xlabel("stage (0 = pre-trained base)")
    ax.set_ylabel("parameters (M)")
    ax.set_xticks(stages)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("Model size over stages")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(paths: Sequence[Path], out: Path) -> Path:
    """Write report.md and the PNG plots to ``out``.

    Every input is checked before anything is written, and the files are made in a staging folder
    and moved in at the end, so a failure leaves no partial report.
    """
    import matplotlib

    matplotlib.use("Agg")
    summaries = summarize([load_result(Path(p)) for p in paths])
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out, prefix=".report-") as staging:
        stage = Path(staging)
        plot_matrices(summaries, stage / PLOT_NAMES[0])
        plot_over_stages(summaries, stage / PLOT_NAMES[1])
        plot_parameters(summaries, stage / PLOT_NAMES[2])
        (stage / REPORT_NAME).write_text(markdown(summaries))
        for name in (*PLOT_NAMES, REPORT_NAME):
            os.replace(stage / name, out / name)
    return out / REPORT_NAME
