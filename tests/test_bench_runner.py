"""``clare bench run`` end to end on a tiny configuration: demos, a base, two stages, the results JSON."""

from __future__ import annotations

import functools
import importlib.util
import json
from dataclasses import replace
from pathlib import Path

import pytest
from typer.testing import CliRunner

from clare.bench.metrics import compute
from clare.bench.prefix import prefix_results
from clare.bench.report import parse_result
from clare_cli import app
from tests.conftest import require

TASKS = ["push", "faucet-close"]
TINY = [
    "--sequence", ",".join(TASKS), "--obs", "state", "--config", "tiny", "--steps", "2", "--rollouts", "2",
    "--episodes", "2", "--pretrain-steps", "2", "--pretrain-episodes", "1", "--pretrain-tasks", "reach",
    "--max-steps", "24", "--text-encoder", "hashed", "--seed", "3",
]  # fmt: skip


def bench_run(method: str, cache: Path, out: Path, *extra: str) -> tuple[int, str]:
    args = ["bench", "run", "--method", method, *TINY, "--cache", str(cache), "--out", str(out), *extra]
    result = CliRunner().invoke(app, args)
    return result.exit_code, result.output


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict:
    require(importlib.util.find_spec("metaworld") is not None, "metaworld is not installed (the sim extra)")
    root = tmp_path_factory.mktemp("bench")
    cache = root / "cache"
    outcome = {"cache": cache}
    for method, extra in (("clare", ["--oracle"]), ("er", []), ("zero_shot", [])):
        code, output = bench_run(method, cache, root / f"{method}.json", *extra)
        assert code == 0, output
        outcome[method] = json.loads((root / f"{method}.json").read_text())
        assert not (root / f"{method}.partial.json").exists()  # removed once the run is complete
    return outcome


@pytest.mark.sim
def test_results_have_every_field_and_a_valid_matrix(runs: dict) -> None:
    for method in ("clare", "er"):
        results = runs[method]
        assert results["method"] == method and results["seed"] == 3 and results["tasks"] == TASKS
        matrix = results["matrix"]
        assert len(matrix) == 2 and all(len(row) == 2 for row in matrix)
        assert matrix[1][0] is None
        assert all(0.0 <= matrix[n][m] <= 1.0 for n in range(2) for m in range(n, 2))
        metrics = compute(matrix)
        assert results["auc"] == pytest.approx(metrics.auc)
        assert results["fwt"] == pytest.approx(metrics.fwt)
        assert results["nbt"] == pytest.approx(metrics.nbt)
        assert len(results["wall_time_per_stage"]) == 2 and min(results["wall_time_per_stage"]) > 0
        assert results["params_base"] > 0
        assert results["config"]["config"] == "tiny" and results["config"]["rollouts"] == 2
        assert [stage["task"] for stage in results["stages"]] == TASKS
        parsed = parse_result(results, method)  # exactly what clare bench report accepts
        assert parsed.stages == 2


@pytest.mark.sim
def test_every_run_starts_with_the_base_on_every_task_and_is_paired(runs: dict) -> None:
    """Stage 0 evaluates the base on the whole sequence before anything is learned; the same base and
    run seed give the same episodes in every method's run, and a model that never changes replays
    each task's episodes exactly at every stage."""
    for method in ("clare", "er", "zero_shot"):
        assert set(runs[method]["zero_shot"]) == set(TASKS) and runs[method]["paired"] is True
    assert runs["clare"]["zero_shot_episode_digest"] == runs["er"]["zero_shot_episode_digest"]
    frozen = runs["zero_shot"]
    assert frozen["params_added_per_stage"] == [0, 0] and frozen["nbt"] == 0.0
    digests = [stage["episode_digest"] for stage in frozen["stages"]]
    assert digests[0][TASKS[0]] == digests[1][TASKS[0]] == frozen["zero_shot_episode_digest"][TASKS[0]]
    assert frozen["matrix"][0] == [frozen["zero_shot"][TASKS[0]]] * 2


@pytest.mark.sim
def test_clare_cells_say_whether_routing_changed_and_nbt_splits_by_it(runs: dict) -> None:
    clare = runs["clare"]
    changed = clare["routing_changed"]
    assert changed[0][0] is None and isinstance(changed[0][1], bool) and changed[1] == [None, None]
    first, second = (stage["episode_digest"][TASKS[0]] for stage in clare["stages"])
    if not changed[0][1]:  # the same routing of every chunk: the same episodes, exactly
        assert first == second
    split = clare["nbt_by_routing"]
    assert split["routing_changed"] + split["routing_unchanged"] == pytest.approx(clare["nbt"])
    assert runs["er"]["routing_changed"] is None and runs["er"]["nbt_by_routing"] is None
    for results in (clare, runs["er"]):
        matrix = results["matrix"]
        assert results["forgetting"] == pytest.approx(matrix[0][0] - matrix[0][1])  # best earlier - final
        assert results["drops"] == pytest.approx(max(0.0, matrix[0][0] - matrix[0][1]))
        assert results["rollouts_matrix"] == [[2, 2], [None, 2]]


@pytest.mark.sim
def test_clare_grows_and_reports_routing_while_er_does_not(runs: dict) -> None:
    clare, er = runs["clare"], runs["er"]
    assert all(added > 0 for added in clare["params_added_per_stage"])
    assert 0.0 <= clare["routing_accuracy"] <= 1.0
    assert len(clare["routing_accuracy_per_stage"]) == 2
    for stage, accuracy in zip(clare["stages"], clare["routing_accuracy_per_stage"], strict=True):
        per_layer = stage["routing_accuracy_per_layer"]
        assert per_layer and min(per_layer.values()) >= accuracy  # every layer right when all are
    assert er["routing_accuracy"] is None and er["params_added_per_stage"] == [0, 0]
    oracle = clare["oracle_matrix"]  # --oracle: every stage evaluated again under oracle routing
    assert oracle[1][0] is None and all(0.0 <= oracle[n][m] <= 1.0 for n in range(2) for m in range(n, 2))
    assert oracle[0][1] == clare["stages"][1]["oracle_success"][TASKS[0]]
    assert clare["oracle_metrics"] == compute(oracle).to_dict()
    assert "oracle_matrix" not in er and "oracle_success" not in er["stages"][0]
    assert prefix_results(clare, 1)["oracle_matrix"] == [[oracle[0][0]]]
    assert er["stages"][1]["replay_episodes"] == 4
    assert clare["params_base"] == er["params_base"]  # one cached base serves both methods
    assert clare["config"]["base"] == er["config"]["base"]


@pytest.mark.sim
def test_a_rerun_takes_demos_and_base_from_the_cache(runs: dict, tmp_path: Path, monkeypatch) -> None:
    import clare.bench.runner as runner

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("the cache should have been used")

    monkeypatch.setattr(runner, "generate_demos", refuse)
    monkeypatch.setattr(runner, "Trainer", refuse)
    partials: list[dict] = []
    monkeypatch.setattr(runner, "write_results", lambda results, out: partials.append(results))
    code, output = bench_run("clare", runs["cache"], tmp_path / "short.json", "--stages", "1")
    assert code == 0, output
    assert partials == [partials[-1]] and partials[-1]["complete"] and partials[-1]["tasks"] == TASKS[:1]
    # The first stage of the two-stage run is exactly the one-stage run.
    cut = prefix_results(runs["clare"], 1)
    assert cut["matrix"] == partials[-1]["matrix"]
    # Trained alike whether the base was pre-trained in this process or loaded from the cache.
    assert cut["stages"][0]["loss"] == partials[-1]["stages"][0]["loss"]
    assert cut["params_added_per_stage"] == partials[-1]["params_added_per_stage"]
    assert cut["routing_counts_per_stage"] == partials[-1]["routing_counts_per_stage"]
    assert parse_result(cut).stages == 1


@pytest.mark.sim
def test_stages_done_so_far_are_reported_after_each_stage(runs: dict, tmp_path: Path) -> None:
    from clare.bench.runner import RunConfig, run_benchmark

    run = RunConfig(
        method="seqfft", sequence=",".join(TASKS), config="tiny", steps=2, rollouts=2, seed=3, episodes=2,
        pretrain_tasks="reach", pretrain_episodes=1, pretrain_steps=2, max_steps=24, text_encoder="hashed",
        cache=str(runs["cache"]),
    )  # fmt: skip
    seen: list[dict] = []
    final = run_benchmark(run, log=lambda line: None, progress=False, on_stage=seen.append)
    assert [r["complete"] for r in seen] == [False, True]
    assert seen[0]["tasks"] == TASKS[:1] and parse_result(seen[0]).stages == 1
    assert seen[1]["matrix"] == final["matrix"]
    assert prefix_results(final, 1)["matrix"] == seen[0]["matrix"]
    with pytest.raises(ValueError, match="k must be in"):
        prefix_results(final, 3)


VOLATILE = (
    "zero_shot_time",
    "wall_time_per_stage",
    "train_time_per_stage",
    "eval_time_per_stage",
    "samples_per_second_per_stage",
)


def comparable(results: dict) -> dict:
    """A results dict without what depends on the clock or on whether the run was resumed."""
    out = {k: v for k, v in results.items() if k not in VOLATILE and k != "resumed_at_stages"}
    out["stages"] = [
        {k: v for k, v in stage.items() if k not in ("timings", "train_seconds", "samples_per_second")}
        for stage in results["stages"]
    ]
    return out


class Interrupted(Exception):
    pass


@pytest.mark.sim
@pytest.mark.parametrize("method", ["clare", "er_bounded", "ewc"])
def test_an_interrupted_run_resumes_to_the_numbers_of_an_uninterrupted_one(
    runs: dict, tmp_path: Path, method: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from clare.baselines import registry
    from clare.bench.runner import RunConfig, run_benchmark

    # EWC's Fisher takes 32 batches a stage; 2 resume the same, in a fraction of the test's time
    monkeypatch.setattr(
        registry,
        "ElasticWeightConsolidation",
        functools.partial(registry.ElasticWeightConsolidation, fisher_batches=2),
    )

    tasks = [*TASKS, "window-close"]
    run = RunConfig(
        method=method, sequence=",".join(tasks), config="tiny", steps=3, rollouts=2, seed=3, episodes=6,
        pretrain_tasks="reach", pretrain_episodes=1, pretrain_steps=2, max_steps=24, text_encoder="hashed",
        cache=str(runs["cache"]),
    )  # fmt: skip
    whole = run_benchmark(run, log=lambda line: None, progress=False)

    def stop_after_two(so_far: dict) -> None:
        if len(so_far["stages"]) == 2:
            raise Interrupted

    state = tmp_path / "state"
    with pytest.raises(Interrupted):
        run_benchmark(run, log=lambda line: None, progress=False, on_stage=stop_after_two, state_dir=state)
    lines: list[str] = []
    resumed = run_benchmark(run, log=lines.append, progress=False, state_dir=state)
    assert any("resuming" in line and "after stage 2" in line for line in lines)
    assert resumed["resumed_at_stages"] == [3] and whole["resumed_at_stages"] == []
    assert comparable(resumed) == comparable(whole)
    # the state belongs to this configuration: another one is refused, not mixed in
    with pytest.raises(ValueError, match="other settings"):
        run_benchmark(replace(run, steps=4), log=lambda line: None, progress=False, state_dir=state)


@pytest.mark.sim
def test_a_run_records_the_kind_of_cpu_of_every_stage_and_where_it_changed(
    runs: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Paired episodes are bit-identical on one kind of CPU only, so a run resumed on another kind says
    at which stage it moved."""
    from clare.bench import runner
    from clare.bench.machine import Machine, this_machine

    run = runner.RunConfig(
        method="seqfft", sequence=",".join(TASKS), config="tiny", steps=2, rollouts=2, seed=3, episodes=2,
        pretrain_tasks="reach", pretrain_episodes=1, pretrain_steps=2, max_steps=24, text_encoder="hashed",
        cache=str(runs["cache"]),
    )  # fmt: skip

    def stop_after_one(so_far: dict) -> None:
        if len(so_far["stages"]) == 1:
            raise Interrupted

    state = tmp_path / "state"
    with pytest.raises(Interrupted):
        runner.run_benchmark(
            run, log=lambda line: None, progress=False, on_stage=stop_after_one, state_dir=state
        )
    elsewhere = Machine("Another CPU", "AVX2", ("avx2", "fma"))
    monkeypatch.setattr(runner, "this_machine", lambda: elsewhere)
    resumed = runner.run_benchmark(run, log=lambda line: None, progress=False, state_dir=state)
    here = this_machine().to_dict()
    assert resumed["zero_shot_machine"] == here
    assert [stage["machine"]["key"] for stage in resumed["stages"]] == [here["key"], elsewhere.key]
    assert resumed["machine_changed_at_stages"] == [2]
    assert resumed["environment"]["machine"]["cpu"] == "Another CPU"
    assert runs["er"]["machine_changed_at_stages"] == [] and runs["er"]["zero_shot_machine"] == here
    assert prefix_results(resumed, 1)["machine_changed_at_stages"] == []


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--method", "gem"], "method must be one of"),
        (["--method", "er", "--stages", "5"], "--stages 5"),
        (["--method", "er", "--sequence", "push,reach"], "outside the sequence"),
        (["--method", "er", "--sequence", "hamer"], "did you mean hammer"),
        (["--method", "er", "--oracle"], "oracle routing is CLARE's; er has no router"),
        (["--method", "er", "--device", "tpu"], "device must be cpu or cuda"),
        (["--method", "er", "--clare-config", '{"gamma": 1}'], "apply to clare only"),
        (["--method", "er", "--replay-episodes", "1"], "replay_episodes applies to er_bounded only"),
        (["--method", "er", "--goal", "secret"], "goal must be one of visible, hidden"),
        (["--method", "er", "--obs", "rgb", "--cameras", "nowhere"], "unknown camera"),
        (["--method", "clare", "--clare-config", "[1]"], "must be a JSON object"),
    ],
)
def test_bad_arguments_are_named_and_nothing_is_written(
    tmp_path: Path, extra: list[str], message: str
) -> None:
    out = tmp_path / "results.json"
    args = ["bench", "run", *TINY, "--cache", str(tmp_path / "cache"), "--out", str(out), *extra]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 1
    assert message in result.output
    assert not out.exists() and not (tmp_path / "cache").exists()


@pytest.mark.skipif(importlib.util.find_spec("torch") is None or __import__("torch").cuda.is_available(),
                    reason="this machine has a CUDA device")  # fmt: skip
def test_cuda_without_a_gpu_is_refused_before_anything_is_written(tmp_path: Path) -> None:
    out = tmp_path / "results.json"
    args = [
        "bench",
        "run",
        "--method",
        "er",
        *TINY,
        "--device",
        "cuda",
        "--cache",
        str(tmp_path / "c"),
        "--out",
        str(out),
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 1 and "no CUDA device is available" in result.output
    assert not out.exists() and not (tmp_path / "c").exists()


def test_runs_sharing_a_cache_read_the_demos_another_run_wrote_meanwhile(tmp_path: Path, monkeypatch) -> None:
    """Two benchmark runs started together generate the same demonstrations; the one whose copy
    lands second reads the first's instead of failing (as a two-lane ablation once did)."""
    import clare.bench.runner as runner
    from clare.bench.runner import ObsConfig
    from clare.data import FeatureSchema
    from clare.data.lerobot import write_lerobot
    from tests.datasets import random_dataset

    theirs = random_dataset(FeatureSchema(5, 2), (4, 3), seed=1)
    ours = random_dataset(FeatureSchema(5, 2), (4, 3), seed=2)
    monkeypatch.setattr(runner, "generate_demos", lambda *args, **kwargs: ours)

    def other_run_first(dataset: object, path: Path) -> Path:
        write_lerobot(theirs, path)  # the other run's copy moves into place first
        return write_lerobot(dataset, path)  # type: ignore[arg-type]

    monkeypatch.setattr(runner, "write_lerobot", other_run_first)
    got = runner.cached_demos("push", ObsConfig(mode="state"), 0, 2, tmp_path, log=lambda message: None)
    assert [e.length for e in got.episodes] == [4, 3]
    assert all((a.state == b.state).all() for a, b in zip(got.episodes, theirs.episodes, strict=True))
