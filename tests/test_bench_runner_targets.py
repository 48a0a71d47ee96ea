"""The issue's targets (CLARE NBT <= 2, AUC >= ER + 10, FWT >= SeqFFT - 5) on synthetic results."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from clare.bench.metrics import compute
from clare.bench.report import parse_result, summarize
from clare.bench.targets import check_targets, main


def result(method: str, seed: int, matrix: list[list[float | None]]) -> dict:
    metrics = compute(matrix)
    return {
        "method": method, "seed": seed, "tasks": ["a", "b"], "matrix": matrix, **metrics.to_dict(),
        "params_base": 10, "params_added_per_stage": [0, 0], "wall_time_per_stage": [1.0, 1.0],
    }  # fmt: skip


CLARE = [[0.6, 0.6], [None, 0.8]]  # AUC 0.7, FWT 0.7, NBT 0
ER = [[0.7, 0.3], [None, 0.6]]  # AUC 0.55
SEQFFT = [[0.9, 0.1], [None, 0.9]]  # FWT 0.9


def test_targets_report_margins_in_percentage_points() -> None:
    runs = [
        parse_result(result(m, s, x))
        for m, x in (("clare", CLARE), ("er", ER), ("seqfft", SEQFFT))
        for s in (0, 1)
    ]
    nbt, auc, fwt = check_targets(summarize(runs))
    assert nbt.met and nbt.value == pytest.approx(0.0) and nbt.margin == pytest.approx(2.0)
    assert auc.met is True and auc.bound == pytest.approx(65.0) and auc.margin == pytest.approx(5.0)
    assert fwt.met is False and fwt.bound == pytest.approx(85.0) and fwt.margin == pytest.approx(-15.0)


def test_a_missing_baseline_leaves_its_target_open(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "clare.json"
    path.write_text(json.dumps(result("clare", 0, CLARE)))
    assert main([str(path)]) == 0
    targets = json.loads(capsys.readouterr().out)
    assert [t["met"] for t in targets] == [True, None, None]
    assert main([str(tmp_path / "missing.json")]) == 1
    assert "no such results file" in capsys.readouterr().err
