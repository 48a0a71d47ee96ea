"""AUC, FWT and NBT against the paper's own numbers, and the errors for malformed matrices."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from clare.bench.metrics import MatrixError, auc, compute, fwt, nbt

# tab:hardware_success_rates of the paper: per stage (row), ER then CLARE for each task learned so far.
HARDWARE_STAGES = [
    [(100, 100)],
    [(100, 80), (70, 50)],
    [(80, 80), (50, 60), (20, 20)],
    [(80, 90), (70, 50), (20, 50), (80, 90)],
    [(60, 90), (50, 60), (10, 30), (50, 90), (30, 50)],
]


def hardware_matrix(column: int) -> list[list[float | None]]:
    """r[n][m] for ER (column 0) or CLARE (column 1): row = task n, column = stage m."""
    size = len(HARDWARE_STAGES)
    return [[None if m < n else HARDWARE_STAGES[m][n][column] for m in range(size)] for n in range(size)]


@pytest.mark.parametrize(
    ("column", "expected"),
    [(0, (51.1, 60.0, 17.1)), (1, (63.3, 62.0, -2.9))],
    ids=["ER", "CLARE"],
)
def test_paper_hardware_table_gives_paper_metrics(column: int, expected: tuple[float, float, float]) -> None:
    metrics = compute(hardware_matrix(column))
    assert metrics.auc == pytest.approx(expected[0], abs=0.05)
    assert metrics.fwt == pytest.approx(expected[1], abs=0.05)
    assert metrics.nbt == pytest.approx(expected[2], abs=0.05)


def test_one_stage() -> None:
    assert auc([[0.7]]) == pytest.approx(0.7)
    assert fwt([[0.7]]) == pytest.approx(0.7)
    assert nbt([[0.7]]) is None  # undefined: nothing can have been forgotten after one stage


def test_nbt_is_not_clipped_and_units_are_kept() -> None:
    improving = [[0.2, 0.6], [None, 0.5]]
    assert nbt(improving) == pytest.approx(-0.4)
    assert auc(improving) == pytest.approx((0.4 + 0.5) / 2)
    assert fwt(improving) == pytest.approx((0.2 + 0.5) / 2)


@pytest.mark.parametrize(
    ("matrix", "message"),
    [
        ([], "non-empty"),
        ([[1.0, 0.5]], "row 0 has 2 entries"),
        ([[1.0, 0.5], [0.3, 0.4]], r"r\[1\]\[0\] must be null"),
        ([[1.0, None], [None, 0.4]], r"r\[0\]\[1\] must be a number"),
        ([[1.0, "x"], [None, 0.4]], r"r\[0\]\[1\] must be a number"),
        ([[float("nan")]], "not finite"),
        ([[1.0, 0.5], "ab"], "row 1 is not a list"),
    ],
)
def test_malformed_matrix_is_named(matrix: list, message: str) -> None:
    with pytest.raises(MatrixError, match=message):
        compute(matrix)


def test_cli_prints_metrics_as_json(tmp_path) -> None:
    from clare_cli import app

    path = tmp_path / "matrix.json"
    path.write_text(json.dumps(hardware_matrix(1)))
    result = CliRunner().invoke(app, ["bench", "metrics", str(path)])
    assert result.exit_code == 0, result.output
    printed = json.loads(result.stdout)
    assert set(printed) == {"auc", "fwt", "nbt"}
    assert printed["auc"] == pytest.approx(63.3, abs=0.05)
    assert printed["nbt"] == pytest.approx(-2.9, abs=0.05)


def test_cli_accepts_results_file_and_rejects_bad_matrix(tmp_path) -> None:
    from clare_cli import app

    results = tmp_path / "results.json"
    results.write_text(json.dumps({"method": "er", "matrix": hardware_matrix(0)}))
    ok = CliRunner().invoke(app, ["bench", "metrics", str(results)])
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["fwt"] == pytest.approx(60.0)

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([[1.0, 0.5], [0.2, 0.3]]))
    failed = CliRunner().invoke(app, ["bench", "metrics", str(bad)])
    assert failed.exit_code != 0
    assert "r[1][0] must be null" in failed.output
