"""The benchmark targets on synthetic results: the CW10 suite (issue 13), the twins suite (issue 24),
margins, bounds, targets left open and the no-change floor."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from clare.bench.metrics import compute, drops, forgetting
from clare.bench.report import parse_result, summarize
from clare.bench.targets import check_targets, main


def result(
    method: str, seed: int, matrix: list[list[float | None]], added: int = 0, sequence: str = "cw10", **extra
) -> dict:
    metrics = compute(matrix).to_dict()
    return {
        "method": method, "seed": seed, "tasks": ["a", "b"], "matrix": matrix, **metrics,
        "params_base": 100, "params_added_per_stage": [added, added], "wall_time_per_stage": [1.0, 1.0],
        "config": {"rollouts": 30, "sequence": sequence}, **extra,
    }  # fmt: skip


def ceiling(diagonal: list[float]) -> dict:
    matrix = [[diagonal[0], None], [None, diagonal[1]]]
    return {
        "method": "per_task_ft", "seed": 0, "tasks": ["a", "b"], "matrix": matrix, "auc": None,
        "fwt": sum(diagonal) / 2, "nbt": None, "params_base": 100, "params_added_per_stage": [0, 0],
        "wall_time_per_stage": [1.0, 1.0],
    }  # fmt: skip


CLARE = [[0.6, 0.6], [None, 0.8]]  # AUC 0.7, FWT 0.7, NBT 0, forgetting 0
ER = [[0.7, 0.3], [None, 0.6]]  # AUC 0.55
ER_BOUNDED = [[0.7, 0.1], [None, 0.6]]  # AUC 0.5
SEQFFT = [[0.9, 0.1], [None, 0.9]]  # FWT 0.9


def test_targets_report_margins() -> None:
    runs = [parse_result(result("clare", s, CLARE, added=2)) for s in (0, 1)]
    runs += [
        parse_result(result(m, 0, x)) for m, x in (("er", ER), ("er_bounded", ER_BOUNDED), ("seqfft", SEQFFT))
    ]
    runs.append(parse_result(ceiling([0.8, 0.7])))
    nbt, drops, per_task, fft, bounded, full, size = check_targets(summarize(runs))
    assert nbt.met and nbt.value == pytest.approx(0.0) and nbt.margin == pytest.approx(1.0)
    assert drops.met and drops.margin == pytest.approx(2.0)
    assert (
        per_task.met is False
        and per_task.bound == pytest.approx(72.0)
        and per_task.margin == pytest.approx(-2.0)
    )
    assert fft.met is False and fft.bound == pytest.approx(85.0)
    assert bounded.met and bounded.bound == pytest.approx(60.0) and bounded.margin == pytest.approx(10.0)
    assert full.met and full.margin == pytest.approx(15.0)
    assert size.met and size.value == pytest.approx(2.0)


def test_drops_count_drops_and_ignore_rises_and_forgetting_is_best_earlier_minus_final() -> None:
    # task a drops 20 points at stage 2 and rises 20 at stage 3: NBT 0 hides it, drops do not
    matrix = [[0.6, 0.4, 0.8], [None, 0.5, 0.5], [None, None, 0.9]]
    assert compute(matrix).nbt == pytest.approx((0.0 + 0.0) / 2)
    assert drops(matrix) == pytest.approx((0.1 + 0.0) / 2)
    # a ended above its best earlier score (-0.2), b where it began (0)
    assert forgetting(matrix) == pytest.approx((-0.2 + 0.0) / 2)
    lost = [[0.9, 0.3, 0.5], [None, 0.8, 0.1], [None, None, 0.7]]
    assert forgetting(lost) == pytest.approx((0.4 + 0.7) / 2)


def test_the_twins_suite_follows_the_clare_runs_sequence() -> None:
    clare = [
        parse_result(result("clare", s, CLARE, added=2, sequence="twins", routing_accuracy=0.95))
        for s in (0, 1)
    ]
    runs = clare + [
        parse_result(result("er", 0, ER, sequence="twins")),
        parse_result(result("er_bounded", 0, ER_BOUNDED, sequence="twins", label="er_bounded_1")),
        parse_result(ceiling([0.8, 0.7])),
    ]
    nbt, forget, bounded, full, per_task, size, routing = check_targets(summarize(runs))
    assert nbt.name == "CLARE NBT <= 1" and nbt.met and forget.name == "CLARE forgetting <= 2" and forget.met
    assert bounded.bound == pytest.approx(60.0) and bounded.met and full.met
    assert per_task.met is False and per_task.margin == pytest.approx(-2.0)
    assert size.met and routing.met and routing.value == pytest.approx(95.0)
    assert check_targets(summarize(clare), "cw10")[1].name.startswith("CLARE drops")
    with pytest.raises(ValueError, match="unknown suite"):
        check_targets(summarize(clare), "libero")


def test_a_missing_baseline_leaves_its_target_open(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "clare.json"
    path.write_text(json.dumps(result("clare", 0, CLARE)))
    assert main([str(path)]) == 0
    targets = json.loads(capsys.readouterr().out)
    assert [t["met"] for t in targets] == [True, True, None, None, None, None, True]
    assert main([str(tmp_path / "missing.json")]) == 1
    assert "no such results file" in capsys.readouterr().err


def test_nbt_and_forgetting_carry_the_no_change_floor_of_clares_runs() -> None:
    certain = [[1.0, 1.0], [None, 1.0]]
    uncertain = [[0.5, 0.5], [None, 0.5]]
    nbt, drops, *rest = check_targets(summarize([parse_result(result("clare", s, certain)) for s in (0, 1)]))
    assert nbt.noise == drops.noise == {
        "no_change_mean": 0.0, "no_change_sd": 0.0, "runs": 2, "rollouts": 30, "redrawn_cells": 1,
    }  # fmt: skip
    nbt, drops, *rest = check_targets(summarize([parse_result(result("clare", 0, uncertain))]))
    # one later stage: NBT = X0 - X1, sd sqrt(2 p (1 - p) / n) = 12.9 points; forgetting its positive part
    assert nbt.noise is not None and nbt.noise["no_change_sd"] == pytest.approx(12.9, rel=0.06)
    assert drops.noise is not None and 4.0 < drops.noise["no_change_mean"] < 6.0
    assert all(target.noise is None for target in rest)
    unrolled = result("clare", 0, uncertain)
    del unrolled["config"]
    assert check_targets(summarize([parse_result(unrolled)]))[0].noise is None


def test_cells_whose_episodes_replayed_add_no_noise_even_when_a_file_lists_only_the_digests() -> None:
    uncertain = [[0.5, 0.5], [None, 0.5]]
    same = [{"episode_digest": {"a": "x"}}, {"episode_digest": {"a": "x", "b": "y"}}]
    other = [{"episode_digest": {"a": "x"}}, {"episode_digest": {"a": "z", "b": "y"}}]
    replayed = check_targets(summarize([parse_result(result("clare", 0, uncertain, stages=same))]))[0]
    redrawn = check_targets(summarize([parse_result(result("clare", 0, uncertain, stages=other))]))[0]
    assert replayed.noise is not None and replayed.noise["redrawn_cells"] == 0
    assert replayed.noise["no_change_sd"] == 0.0
    assert redrawn.noise is not None and redrawn.noise["redrawn_cells"] == 1
    assert redrawn.noise["no_change_sd"] > 5
