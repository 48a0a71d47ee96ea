"""Benchmark reports from results files: the Table II Markdown, the PNG plots, and bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from clare.bench.metrics import compute
from clare.bench.report import PLOT_NAMES, REPORT_NAME, ReportError, write_report

TASKS = ["hammer", "push-wall", "faucet-close"]


def results_file(
    tmp: Path, method: str, seed: int, matrix: list[list[float | None]], **extra: object
) -> Path:
    metrics = compute(matrix)
    data = {
        "method": method,
        "config": {"preset": "small", "obs": "state"},
        "seed": seed,
        "tasks": TASKS,
        "matrix": matrix,
        "auc": metrics.auc,
        "fwt": metrics.fwt,
        "nbt": metrics.nbt,
        "routing_accuracy": None,
        "params_base": 1_000_000,
        "params_added_per_stage": [50_000, 20_000, 0],
        "wall_time_per_stage": [12.0, 11.0, 13.0],
    }
    data.update(extra)
    path = tmp / f"{method}-{seed}.json"
    path.write_text(json.dumps(data))
    return path


def routed_stages(per_layer: dict[str, float]) -> list[dict]:
    return [{"stage": 1}, {"stage": 2}, {"stage": 3, "routing_accuracy_per_layer": per_layer}]


def clare_and_er(tmp: Path) -> list[Path]:
    return [
        results_file(
            tmp,
            "clare",
            0,
            [[0.8, 0.8, 0.8], [None, 0.6, 0.7], [None, None, 0.9]],
            routing_accuracy=0.9,
            stages=routed_stages({"proj_state": 0.9, "adaln.0": 1.0}),
        ),
        results_file(
            tmp,
            "clare",
            1,
            [[0.6, 0.6, 0.6], [None, 0.4, 0.5], [None, None, 0.7]],
            routing_accuracy=0.8,
            stages=routed_stages({"proj_state": 0.8, "adaln.0": 0.96}),
        ),
        results_file(tmp, "er", 0, [[0.9, 0.5, 0.3], [None, 0.8, 0.4], [None, None, 0.9]]),
        results_file(tmp, "er", 1, [[0.9, 0.3, 0.1], [None, 0.8, 0.6], [None, None, 0.7]]),
    ]


def test_report_table_has_means_and_standard_errors(tmp_path: Path) -> None:
    out = tmp_path / "report"
    path = write_report(clare_and_er(tmp_path), out)
    assert path == out / REPORT_NAME
    text = path.read_text()
    rows: dict[str, str] = {}
    for line in text.splitlines():  # the first row of each method is its Table II row
        if line.startswith(("| clare |", "| er |")):
            rows.setdefault(line.split("|")[1].strip(), line)
    clare = [cell.strip() for cell in rows["clare"].split("|")[1:-1]]
    er = [cell.strip() for cell in rows["er"].split("|")[1:-1]]
    # clare seed 0: auc (0.8 + 0.65 + 0.9)/3 = 78.3, seed 1: 58.3 -> 68.3; sample std 14.1 over 2 seeds:
    # SE 10.0. No stage-0 row in these files: no FWT above zero-shot.
    assert clare[:6] == ["clare", "0, 1", "68.3 ± 10.0", "66.7 ± 10.0", "NA", "-5.0 ± 0.0"]
    assert clare[6] == "-5.0 ± 0.0"  # forgetting: task 2 ended above its best earlier score
    assert clare[7] == "0.0 ± 0.0"  # it only rose: no drops
    assert clare[8] == "85.0 ± 5.0"
    assert er[8] == "NA"
    # er nbt seed 0: ((0.9-0.5 + 0.9-0.3)/2 + 0.4)/2 = 45.0; seed 1: ((0.6+0.8)/2 + 0.2)/2 = 45.0
    # er forgetting seed 0: (0.9-0.3 + 0.8-0.4)/2 = 50.0; seed 1: (0.9-0.1 + 0.8-0.6)/2 = 50.0
    assert er[5] == "45.0 ± 0.0" and er[6] == "50.0 ± 0.0" and er[7] == "45.0 ± 0.0"
    assert clare[9] == "2.33 ± 0.00"  # (50k + 20k + 0) / 3 stages of a 1 M base
    assert "| 2. push-wall | – | 50 | 60 |" in text
    for name in PLOT_NAMES:
        assert f"]({name})" in text
    assert "| er | 1 | er-1.json | NA | no | no (one sitting) | 0.6 |" in text  # 36 s over three stages
    assert '{"obs": "state", "preset": "small"}' in text
    assert "## clare: routing accuracy per layer after the last stage, %" in text
    assert "| proj_state | 85.0 ± 5.0 |" in text and "| adaln.0 | 98.0 ± 2.0 |" in text
    assert "## er: routing accuracy per layer" not in text


def test_a_single_run_has_no_seed_error_its_binomial_error_apart_and_the_reference_its_fwt(
    tmp_path: Path,
) -> None:
    paths = [results_file(tmp_path, "seqfft", 0, [[0.5, 0.1, 0.0], [None, 0.5, 0.2], [None, None, 0.9]],
                          config={"rollouts": 30}, resumed_at_stages=[2])]  # fmt: skip
    ceiling = results_file(tmp_path, "per_task_ft", 0, [[0.5, 0.5, 0.5], [None, 0.5, 0.5], [None, None, 0.9]])
    data = json.loads(ceiling.read_text())
    data.update(auc=None, nbt=None, fwt=(0.5 + 0.5 + 0.9) / 3)
    data["matrix"] = [[0.5, None, None], [None, 0.5, None], [None, None, 0.9]]  # its own task only
    ceiling.write_text(json.dumps(data))
    text = write_report([*paths, ceiling], tmp_path / "report").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| seqfft |")]
    assert "| 63.3 |" in rows[0] and "±" not in rows[0].split("|")[4]  # one seed: no error bar
    # FWT's binomial SE: sqrt(0.25 + 0.25 + 0.09) / 30) / 3 = 4.68 points, in the table of its own
    assert rows[1].split("|")[4].strip() == "4.7"
    assert "| seqfft | 0 | seqfft-0.json | 30 | no | 2 |" in text
    reference = next(line for line in text.splitlines() if line.startswith("| per_task_ref |"))  # legacy name
    assert [c.strip() for c in reference.split("|")[3:7]] == ["NA", "63.3", "NA", "NA"]


def test_the_zero_shot_row_and_the_routing_split_of_paired_runs(tmp_path: Path) -> None:
    zero = {"hammer": 0.2, "push-wall": 0.5, "faucet-close": 0.0}
    digest = {"hammer": "a1", "push-wall": "b2", "faucet-close": "c3"}
    matrix = [[0.8, 0.7, 0.7], [None, 0.6, 0.6], [None, None, 0.9]]  # NBT (0.1 + 0) / 2 = 5 points
    split = {"routing_changed": 0.05, "routing_unchanged": 0.0}
    paired = {"zero_shot": zero, "zero_shot_episode_digest": digest, "paired": True, "nbt_by_routing": split}
    paths = [
        results_file(tmp_path, "clare", 0, matrix, **paired),
        results_file(tmp_path, "er", 0, [[0.9, 0.5, 0.3], [None, 0.8, 0.4], [None, None, 0.9]], **paired),
    ]
    other = {**paired, "zero_shot_episode_digest": {**digest, "hammer": "zz"}}
    forgot = [[0.9, 0.1, 0.0], [None, 0.8, 0.1], [None, None, 0.9]]
    paths.append(results_file(tmp_path, "seqfft", 0, forgot, **other))
    text = write_report(paths, tmp_path / "report").read_text()
    clare = next(line for line in text.splitlines() if line.startswith("| clare |")).split("|")
    assert clare[5].strip() == "53.3"  # FWT 76.7, above the base's mean of 23.3 on the same tasks
    assert "| 0 | 20 | 50 | 0 | 23.3 | NO, success rates equal (3 runs) |" in text  # seqfft's episodes differ
    assert "| clare | 5.0 | 5.0 | 0.0 |" in text
    assert "another kind of CPU than the stage before:" not in text  # no run records a change


def test_the_report_tells_a_change_of_cpu_from_a_change_of_the_episodes(tmp_path: Path) -> None:
    """Paired episodes are bit-identical on one kind of CPU: where a seed's runs saw different stage-0
    episodes, the report says whether their success rates agree and whether the runs record different
    kinds of CPU, and it names the stages a routed run ran on another kind than the stage before."""
    zero = {"hammer": 0.2, "push-wall": 0.5, "faucet-close": 0.0}
    digest = {"hammer": "a1", "push-wall": "b2", "faucet-close": "c3"}
    matrix = [[0.8, 0.7, 0.7], [None, 0.6, 0.6], [None, None, 0.9]]
    split = {"routing_changed": 0.05, "routing_unchanged": 0.0}
    paired = {"zero_shot": zero, "zero_shot_episode_digest": digest, "paired": True, "nbt_by_routing": split}
    here, there = {"key": "2001d35c"}, {"key": "9f00aa11"}
    paths = [
        results_file(
            tmp_path, "clare", 1, matrix, **paired, zero_shot_machine=here, machine_changed_at_stages=[2],
        ),
        results_file(
            tmp_path, "er", 1, matrix, **{**paired, "zero_shot_episode_digest": {**digest, "hammer": "zz"}},
            zero_shot_machine=there, machine_changed_at_stages=[],
        ),
        results_file(
            tmp_path, "seqfft", 2, matrix, **paired, zero_shot_machine=here, machine_changed_at_stages=[],
        ),
        results_file(
            tmp_path, "er", 2, matrix,
            **{**paired, "zero_shot": {**zero, "hammer": 0.3}, "zero_shot_episode_digest": {"hammer": "y"}},
            zero_shot_machine=here, machine_changed_at_stages=[],
        ),
    ]  # fmt: skip
    text = write_report(paths, tmp_path / "report").read_text()
    assert "| 23.3 | NO, success rates equal, 2 kinds of CPU (2 runs) |" in text  # seed 1
    assert "| NO, success rates differ (2 runs) |" in text  # seed 2: one machine, other episodes
    assert "Stages run on another kind of CPU than the stage before: clare seed 1 at stage 2." in text


def test_per_task_tables_set_every_method_beside_the_base_just_after_learning_and_at_the_end(
    tmp_path: Path,
) -> None:
    """FWT's and AUC's terms and the final column, task by task: the mean over seeds of each method's
    diagonal, row means from each task's stage on and last column, beside the base's stage-0 row; a
    current-task-only method has the diagonal alone."""
    paths = clare_and_er(tmp_path)
    zero = {"hammer": 0.2, "push-wall": 0.5, "faucet-close": 0.0}
    for path in paths[:2]:  # the stage-0 row, recorded by both of clare's seeds
        data = json.loads(path.read_text())
        path.write_text(json.dumps({**data, "zero_shot": zero}))
    reference = results_file(
        tmp_path, "per_task_ref", 0, [[0.5, 0.5, 0.5], [None, 1.0, 1.0], [None, None, 0.3]]
    )
    data = json.loads(reference.read_text())
    data.update(auc=None, nbt=None, fwt=0.6, matrix=[[0.5, None, None], [None, 1.0, None], [None, None, 0.3]])
    reference.write_text(json.dumps(data))
    text = write_report([*paths, reference], tmp_path / "report").read_text()
    just = text.split("## Per task, just after learning it")[1].split("##")[0]
    assert "| Task | zero-shot | clare | er | per_task_ref |" in just
    # clare's diagonals (0.8, 0.6, 0.9) and (0.6, 0.4, 0.7); er's (0.9, 0.8, 0.9) and (0.9, 0.8, 0.7)
    assert "| 2. push-wall | 50 | 50 | 80 | 100 |" in just
    assert "| Mean | 23.3 | 66.7 | 83.3 | 60.0 |" in just  # each method's mean is its FWT
    auc = text.split("## Per task, mean from its stage on")[1].split("##")[0]
    assert "| Task | zero-shot | clare | er |" in auc  # the reference has no row to average
    # clare's last row averages 0.9 and 0.7; er's push-wall rows (0.8, 0.4) and (0.8, 0.6) average 0.65
    assert "| 2. push-wall | 50 | 55 | 65 |" in auc and "| 3. faucet-close | 0 | 80 | 80 |" in auc
    assert "| Mean | 23.3 | 68.3 |" in auc  # clare's AUC, 78.3 and 58.3 over its seeds
    final = text.split("## Per task, after the last stage")[1].split("##")[0]
    assert "| Task | zero-shot | clare | er |" in final  # the reference has no last column
    # clare's last columns (0.8, 0.7, 0.9) and (0.6, 0.5, 0.7); er's (0.3, 0.4, 0.9) and (0.1, 0.6, 0.7)
    assert "| 1. hammer | 20 | 70 | 20 |" in final
    assert "| Mean | 23.3 | 70.0 | 50.0 |" in final


def test_report_writes_readable_pngs(tmp_path: Path) -> None:
    out = tmp_path / "report"
    write_report(clare_and_er(tmp_path), out)
    for name in PLOT_NAMES:
        with Image.open(out / name) as image:
            assert image.format == "PNG"
            assert image.width > 300 and image.height > 200
            assert len(np.unique(np.asarray(image.convert("L")))) > 10  # something was drawn
    assert not [p for p in out.iterdir() if p.name.startswith(".report-")]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"auc": 0.99}, "recorded auc 0.99 does not match its matrix"),
        ({"matrix": [[80, 80, 80], [None, 60, 70], [None, None, 90]]}, r"success rates in \[0, 1\]"),
        ({"matrix": [[0.5, 0.5], [None, 0.5]]}, "2 rows for 3 tasks"),
        ({"params_added_per_stage": [1, 2]}, "one entry per stage"),
        ({"stages": routed_stages({"proj_state": 1.5})}, "'routing_accuracy_per_layer' must map layer"),
        ({"method": ""}, "'method' must be a non-empty string"),
    ],
)
def test_bad_results_are_named_and_nothing_is_written(tmp_path: Path, change: dict, message: str) -> None:
    good = results_file(tmp_path, "er", 0, [[0.9, 0.5, 0.3], [None, 0.8, 0.4], [None, None, 0.9]])
    data = json.loads(good.read_text())
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**data, **change}))
    out = tmp_path / "report"
    with pytest.raises(ReportError, match=message) as error:
        write_report([good, bad], out)
    assert "bad.json" in str(error.value)
    assert not out.exists()


def test_missing_fields_and_mixed_sequences(tmp_path: Path) -> None:
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({"method": "er"}))
    with pytest.raises(ReportError, match="missing field"):
        write_report([broken], tmp_path / "out")
    first = results_file(tmp_path, "er", 0, [[0.9, 0.5, 0.3], [None, 0.8, 0.4], [None, None, 0.9]])
    other = results_file(tmp_path, "er", 1, [[0.9, 0.5, 0.3], [None, 0.8, 0.4], [None, None, 0.9]])
    data = json.loads(other.read_text())
    data["tasks"] = ["push", "reach", "hammer"]
    other.write_text(json.dumps(data))
    with pytest.raises(ReportError, match="differs"):
        write_report([first, other], tmp_path / "out")
    with pytest.raises(ReportError, match="second er run with seed 0"):
        write_report([first, first], tmp_path / "out")


def test_cli_report(tmp_path: Path) -> None:
    from clare_cli import app

    out = tmp_path / "cli-report"
    result = CliRunner().invoke(
        app, ["bench", "report", *map(str, clare_and_er(tmp_path)), "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert (out / REPORT_NAME).is_file()
    failed = CliRunner().invoke(app, ["bench", "report", str(tmp_path / "nope.json"), "--out", str(out)])
    assert failed.exit_code == 1
    assert "no such results file" in failed.output


def test_ablation_rows_are_told_apart_by_their_clare_configuration(tmp_path: Path) -> None:
    matrix = [[0.8, 0.8, 0.8], [None, 0.6, 0.7], [None, None, 0.9]]
    paths = []
    for kind in ("cond", "projections"):  # both would be clare-0.json: keep each under its row's name
        path = results_file(tmp_path, "clare", 0, matrix, config={"clare": {"layer_kind": kind}})
        paths.append(path.rename(tmp_path / f"{kind}.json"))
    text = write_report(paths, tmp_path / "report").read_text()
    assert '| clare (layer_kind="cond") | 0 |' in text and '| clare (layer_kind="projections") | 0 |' in text
