"""CLARE learning four far-apart synthetic tasks stage by stage: no forgetting, routing, checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from clare.continual import CheckpointError, ClarePolicy, load_version, run_stage, save_base, save_stage
from tests.test_continual_support import held_out_batch, small_config, task_dataset, tiny_base

TASKS = 4
CONFIG = small_config(adapter_steps=200, discriminator_steps=200)


def single(batch: dict, i: int) -> dict:
    return {"observation.state": batch["observation.state"][i : i + 1], "task": batch["task"][i : i + 1]}


def mixed_held_out() -> dict:
    parts = [held_out_batch(task, 16) for task in range(TASKS)]
    return {
        "observation.state": torch.cat([p["observation.state"] for p in parts]),
        "task": [t for p in parts for t in p["task"]],
    }


def per_sample(model: ClarePolicy, batch: dict, seed: int = 11) -> list[tuple[torch.Tensor, dict[str, int]]]:
    """Chunk and chosen adapters of each sample, routed alone (batch 1)."""
    results = []
    for i in range(batch["observation.state"].shape[0]):
        chunk, report = model.predict_with_routing(single(batch, i), seed=seed)
        results.append((chunk[0], {name: int(a[0]) for name, a in report.adapters().items()}))
    return results


@pytest.fixture(scope="module")
def history(tmp_path_factory: pytest.TempPathFactory) -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("clare")
    model = ClarePolicy(tiny_base(), CONFIG)
    save_base(model, root / "base")
    mixed = mixed_held_out()
    states = [{k: v.clone() for k, v in model.state_dict().items()}]
    records, versions, tasks_at_stage, stage_dirs = [], [], {}, []
    for task in range(TASKS):
        records.append(run_stage(model, task_dataset(task), CONFIG))
        stage_dirs.append(save_stage(model, model.num_stages, root / f"stage-{model.num_stages}"))
        states.append({k: v.clone() for k, v in model.state_dict().items()})
        chunk, report = model.predict_with_routing(mixed, seed=3)
        versions.append((chunk, report.adapters()))
        tasks_at_stage[task] = per_sample(model, held_out_batch(task, 16))
    yield {
        "model": model,
        "root": root,
        "mixed": mixed,
        "states": states,
        "records": records,
        "versions": versions,
        "learned": tasks_at_stage,
        "stage_dirs": stage_dirs,
    }
    torch.set_num_threads(threads)


def test_every_pre_existing_tensor_is_bit_identical_after_each_stage(history: dict) -> None:
    states = history["states"]
    for stage in range(1, len(states)):
        before, after = states[stage - 1], states[stage]
        changed = [k for k, v in before.items() if not torch.equal(after[k], v)]
        assert not changed, f"stage {stage} modified {changed[:5]}"
        added = set(after) - set(before)
        assert added and all(f".discriminators.{stage - 1}." in k or ".adapters." in k for k in added)


def test_a_learned_task_gives_the_same_chunk_three_stages_later(history: dict) -> None:
    model = history["model"]
    assert model.num_stages == TASKS
    then = history["learned"][0]  # task 0, right after stage 1
    now = per_sample(model, held_out_batch(0, 16))  # after stages 2, 3 and 4
    same_route = [i for i, ((_, a), (_, b)) in enumerate(zip(then, now, strict=True)) if a == b]
    assert len(same_route) >= 0.95 * len(then)
    for i in same_route:
        assert torch.equal(then[i][0], now[i][0]), f"sample {i} changed although its route did not"


def test_routing_accuracy_on_held_out_frames_of_every_task(history: dict) -> None:
    model = history["model"]
    for task in range(TASKS):
        links = model.stage_links(task + 1)
        _, report = model.predict_with_routing(held_out_batch(task, 40), seed=0)
        correct = torch.ones(40, dtype=torch.bool)
        for name, adapters in report.adapters().items():
            correct &= adapters == links[name]
        assert correct.float().mean() >= 0.95, f"task {task}: routing accuracy {correct.float().mean():.2f}"


def test_the_learned_tasks_are_actually_learned(history: dict) -> None:
    model = history["model"]
    base = tiny_base()
    for task in range(TASKS):
        batch = held_out_batch(task, 16)
        target = batch["action"]
        clare_error = (model.predict_action_chunk(batch, seed=0) - target).abs().mean()
        base_error = (base.predict_action_chunk(batch, seed=0) - target).abs().mean()
        assert clare_error < 0.6 * base_error, f"task {task}: {clare_error:.3f} vs base {base_error:.3f}"


def test_stage_records_describe_the_expansion(history: dict) -> None:
    records = history["records"]
    model = history["model"]
    first = records[0]
    assert first.stage == 1 and first.tasks == ["task 0"] and first.adapters_added == len(model.layer_names)
    assert all(layer.z_scores == [] and layer.expanded for layer in first.layers)
    for record in records[1:]:
        for layer in record.layers:
            assert len(layer.z_scores) == len(layer.mean_errors) == record.stage - 1
            assert (
                layer.expanded == all(z > CONFIG.gamma for z in layer.z_scores) or layer is record.layers[0]
            )
            assert len(layer.links) == record.stage and layer.discriminator == record.stage - 1
        # far-apart tasks look new to every old discriminator of the state projection
        assert min(record.layers[0].z_scores) > CONFIG.gamma and record.layers[0].expanded
        assert record.parameters_added > 0 and set(record.timings) >= {"adapters", "discriminators", "total"}
        json.dumps(record.to_dict())


def test_novelty_is_higher_for_an_unseen_task(history: dict) -> None:
    model = history["model"]
    _, known = model.predict_with_routing(history["mixed"], seed=0)
    unseen = held_out_batch(TASKS, 16)  # the next corner: no stage has seen it
    _, novel = model.predict_with_routing(unseen, seed=0)
    assert novel.novelty().min() > known.novelty().max()


def test_every_version_loads_and_reproduces_its_outputs(history: dict) -> None:
    root, dirs = history["root"], history["stage_dirs"]
    for n in (1, 3, 4):
        model = load_version(root / "base", dirs[:n])
        assert model.num_stages == n
        chunk, report = model.predict_with_routing(history["mixed"], seed=3)
        expected_chunk, expected_adapters = history["versions"][n - 1]
        assert torch.equal(chunk, expected_chunk)
        assert all(torch.equal(report.adapters()[k], v) for k, v in expected_adapters.items())
        state, saved = model.state_dict(), history["states"][n]
        assert set(state) == set(saved) and all(torch.equal(state[k], v) for k, v in saved.items())


def test_stage_files_hold_only_that_stages_tensors(history: dict) -> None:
    from safetensors.torch import load_file

    for n, directory in enumerate(history["stage_dirs"], 1):
        keys = set(load_file(str(Path(directory) / "stage.safetensors")))
        assert keys == set(history["states"][n]) - set(history["states"][n - 1])


def test_checkpoint_misuse_is_refused(history: dict, tmp_path: Path) -> None:
    root, dirs = history["root"], history["stage_dirs"]
    with pytest.raises(CheckpointError, match="stage 2, but stage 1 comes next"):
        load_version(root / "base", [dirs[1]])
    with pytest.raises(CheckpointError, match="not empty"):
        save_stage(history["model"], 1, dirs[0])
    with pytest.raises(CheckpointError, match="before its first stage"):
        save_base(history["model"], tmp_path / "again")
    with pytest.raises(CheckpointError, match="clare.json is missing"):
        load_version(tmp_path, [])
    assert not any(p.name.startswith(".") for p in root.iterdir()), "a staging directory was left behind"


def test_a_familiar_task_adds_auxiliary_discriminators_after_reload(history: dict) -> None:
    model = load_version(history["root"] / "base", history["stage_dirs"])
    before = {k: v.clone() for k, v in model.state_dict().items()}
    record = run_stage(model, task_dataset(0, seed=7), CONFIG)  # task 0 again, new demonstrations
    first = history["model"].stage_links(1)
    assert record.layers[0].z_scores[0] < CONFIG.gamma  # stage 1's discriminator knows this data
    assert record.adapters_added < len(model.layer_names)  # sub-linear growth
    for layer in record.layers:
        if not layer.expanded:
            assert layer.adapter == first[layer.name], f"{layer.name} linked away from task 0's adapter"
    state = model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in before.items())
