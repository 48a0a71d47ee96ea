"""clare.continual without training: configuration, modules, the expansion rule, routing mechanics."""

from __future__ import annotations

import copy
import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from clare.continual import (
    CheckpointError,
    ClareConfig,
    ClarePolicy,
    LayerEvidence,
    StageRecord,
    load_version,
    plan_expansion,
    run_stage,
    save_base,
    save_stage,
)
from clare.continual.adapters import LoRAAdapter, MLPAdapter
from clare.continual.discriminators import Discriminator
from clare.continual.stack import StackedDiscriminators
from clare.data import EpisodeDataset, FeatureSchema
from tests.test_continual_support import (
    held_out_batch,
    small_config,
    synthesize_stage,
    task_dataset,
    tiny_base,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def grown_model(stages: int, seed: int = 0, kind: str = "projections_adaln") -> ClarePolicy:
    model = ClarePolicy(tiny_base(), small_config(layer_kind=kind))
    generator = torch.Generator().manual_seed(seed)
    names = model.layer_names
    for stage in range(stages):
        synthesize_stage(model, {names[0]: True, names[stage % len(names)]: True}, generator)
    return model


def mixed_batch(size: int = 12) -> dict:
    parts = [held_out_batch(task, size // 4) for task in range(4)]
    return {
        "observation.state": torch.cat([p["observation.state"] for p in parts]),
        "task": [t for p in parts for t in p["task"]],
    }


# configuration -----------------------------------------------------------------------------------
def test_config_round_trip_and_presets() -> None:
    paper = ClareConfig.preset("paper")
    assert paper.adapter_width == 1024 and paper.discriminator_hidden == (256, 128, 256)
    assert paper.adapter_steps == 20_000 and paper.discriminator_steps == 2_000 and paper.gamma == 2.5
    restored = ClareConfig.from_dict(json.loads(json.dumps(paper.to_dict())))
    assert restored == paper
    with pytest.raises(ValueError, match="unknown ClareConfig fields"):
        ClareConfig.from_dict({**paper.to_dict(), "typo": 1})
    # a configuration stored before the statistics became exact still loads
    assert ClareConfig.from_dict({**paper.to_dict(), "ema_momentum": 0.1}) == paper
    # one stored before bottlenecks were linear keeps the ReLU its discriminators were trained with
    legacy = {k: v for k, v in paper.to_dict().items() if k != "discriminator_bottleneck"}
    assert ClareConfig.from_dict(legacy).discriminator_bottleneck == "relu"
    assert paper.discriminator_bottleneck == "linear"
    assert paper.layer_kind == "cond" and paper.z_score == "absolute"
    with pytest.raises(ValueError, match="unknown CLARE preset"):
        ClareConfig.preset("huge")


def test_widths_and_discriminator_sizes_per_layer_by_prefix() -> None:
    config = ClareConfig(
        adapter_width=8,
        adapter_widths={"proj_": 4, "proj_cond": 96},
        discriminator_hiddens={"proj_text": (8, 2, 8)},
    )
    assert [config.width_for(n) for n in ("proj_cond", "proj_text", "decoder.blocks.0.adaln")] == [96, 4, 8]
    assert config.hidden_for("proj_text") == (8, 2, 8) and config.hidden_for("proj_cond") == (32, 8, 32)
    assert ClareConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    model = ClarePolicy(tiny_base(), small_config(discriminator_hiddens={"proj_cond": [6, 3, 6]}))
    synthesize_stage(model, {}, torch.Generator().manual_seed(0))
    sizes = [linear.out_features for linear in model.layer("proj_cond").discriminator_of(1).linears]
    assert sizes == [6, 3, 6, model.layer("proj_cond").in_features]
    assert [lin.out_features for lin in model.layer("proj_state").discriminator_of(1).linears][:3] == [
        16,
        4,
        16,
    ]


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("adapter", "moe", "adapter must be one of"),
        ("adapter_width", 0, "adapter_width must be positive"),
        ("z_score", "squared", "z_score must be one of"),
        ("std_floor_ratio", -0.1, "std_floor_ratio"),
        ("adapter_widths", {"proj_cond": 0}, "adapter_widths"),
        ("grad_clip", math.inf, "grad_clip"),
        ("discriminator_hiddens", {"proj_cond": []}, "discriminator_hiddens"),
        ("gamma", math.nan, "gamma must be finite"),
        ("discriminator_hidden", (), "discriminator_hidden"),
        ("adapter_lr", -1.0, "adapter_lr"),
    ],
)
def test_config_rejects_bad_values(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ClareConfig(**{field: value})


# modules -----------------------------------------------------------------------------------------
def test_new_adapters_start_as_zero_delta_and_can_learn() -> None:
    x = torch.randn(5, 7)
    for adapter in (MLPAdapter(7, 3, 16), LoRAAdapter(7, 3, 4, alpha=8.0)):
        assert torch.equal(adapter(x), torch.zeros(5, 3))
        loss = (adapter(x) - torch.ones(5, 3)).pow(2).mean()
        loss.backward()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in adapter.parameters())


def test_stacked_errors_equal_each_discriminator_alone() -> None:
    torch.manual_seed(0)
    discriminators = [Discriminator(6, (8, 3, 8)) for _ in range(5)]
    for d in discriminators:
        d.error_mean.fill_(torch.rand(()).item())
        d.error_std.fill_(0.5)
    x_flat, x_tokens = torch.randn(9, 6), torch.randn(9, 4, 6)
    alone = [torch.stack([d.error(x) for d in discriminators]) for x in (x_flat, x_tokens)]
    stack = StackedDiscriminators.adopt(discriminators)
    for x, expected in zip((x_flat, x_tokens), alone, strict=True):
        errors = stack.errors(x)
        assert errors.shape == (5, 9)
        torch.testing.assert_close(errors, expected, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(torch.stack([d.error(x) for d in discriminators]), expected)
    z = stack.z_scores(errors, 0.0, absolute=False)
    torch.testing.assert_close(z[2], (errors[2] - discriminators[2].error_mean) / 0.5)
    torch.testing.assert_close(stack.z_scores(errors, 0.0, absolute=True), z.abs())


def test_the_bottleneck_is_linear_unless_asked_for_and_the_stack_agrees() -> None:
    from clare.continual.discriminators import activated

    assert activated((32, 8, 32), "linear") == [True, False, True, False]
    assert activated((32, 8, 32), "relu") == [True, True, True, False]
    torch.manual_seed(1)
    x = torch.randn(7, 6)
    for bottleneck in ("linear", "relu"):
        discriminators = [Discriminator(6, (8, 2, 8), bottleneck) for _ in range(3)]
        alone = torch.stack([d.error(x) for d in discriminators])
        torch.testing.assert_close(StackedDiscriminators.adopt(discriminators).errors(x), alone)
    linear = Discriminator(6, (8, 2, 8), "linear")
    relu = Discriminator(6, (8, 2, 8), "relu")
    relu.load_state_dict(linear.state_dict())
    assert not torch.allclose(linear.error(x), relu.error(x))


def test_stacks_are_the_storage_of_the_discriminators() -> None:
    discriminators = [Discriminator(6, (8, 3, 8)) for _ in range(3)]
    stack = StackedDiscriminators.adopt(discriminators)
    x = torch.randn(4, 6)
    with torch.no_grad():
        discriminators[1].linears[0].weight.add_(1.0)
    discriminators[2].set_statistics(torch.tensor([7.0, 9.0]), torch.zeros(2, 6))
    torch.testing.assert_close(stack.errors(x)[1], discriminators[1].error(x))
    assert float(stack.error_mean[2]) == 8.0 and float(stack.error_std[2]) == 1.0


def test_error_statistics_are_exactly_those_of_all_the_errors() -> None:
    d = Discriminator(3, (4,))
    assert not d.has_input_mean  # nothing learned yet, or a stage saved before inputs were recorded
    errors = torch.tensor([1.0, 3.0, 5.0, 5.0, 6.0])
    inputs = torch.arange(15.0).view(5, 3)
    d.set_statistics(errors, inputs)
    assert float(d.error_mean) == pytest.approx(4.0) and float(d.error_std) == pytest.approx(
        float(errors.std(unbiased=False))
    )
    assert int(d.num_updates) == 5
    assert d.has_input_mean and d.input_mean.tolist() == [6.0, 7.0, 8.0]
    # order and batching cannot matter: the same errors in any order give the same statistics
    d.set_statistics(errors.flip(0), inputs.flip(0))
    assert float(d.error_mean) == pytest.approx(4.0) and d.input_mean.tolist() == [6.0, 7.0, 8.0]
    with pytest.raises(ValueError, match="width 4"):
        d.set_statistics(errors, torch.zeros(5, 4))


def test_the_effective_std_is_floored_at_a_share_of_the_mean() -> None:
    from clare.continual.discriminators import effective_std, near_constant

    mean, std = torch.tensor([2.0, 2.0, 0.0]), torch.tensor([1.0, 1e-8, 0.0])
    torch.testing.assert_close(effective_std(mean, std, 0.1), torch.tensor([1.0, 0.2, 1e-6]))
    assert near_constant(mean, std).tolist() == [False, True, True]


def test_modules_are_frozen_from_creation_and_after_loading(tmp_path: Path) -> None:
    model = grown_model(2)
    assert not any(p.requires_grad for p in model.parameters())
    save_base(ClarePolicy(tiny_base(), small_config()), tmp_path / "base")
    dirs = [save_stage(model, s, tmp_path / f"stage-{s}") for s in (1, 2)]
    loaded = load_version(tmp_path / "base", dirs)
    assert not any(p.requires_grad for p in loaded.parameters())
    run_stage(loaded, task_dataset(3), small_config(adapter_steps=3, discriminator_steps=3))
    assert not any(p.requires_grad for p in loaded.parameters())


def test_a_trained_stage_records_its_instruction_and_an_older_stage_without_it_still_loads(
    tmp_path: Path,
) -> None:
    """Training records each new discriminator's input mean: at the text projection, exactly the
    stage's encoded instruction. A stage saved before that (no input mean in its file) loads with the
    mean unrecorded, every other tensor as saved; a stage missing any other tensor is still refused."""
    from safetensors.torch import load_file, save_file

    from clare.continual.checkpoint import STAGE_WEIGHTS

    model = ClarePolicy(tiny_base(text_encoder="hashed"), small_config())
    run_stage(model, task_dataset(1), small_config(adapter_steps=2, discriminator_steps=2))
    text = model.layer("proj_text").discriminator_of(1)
    assert all(layer.discriminator_of(1).has_input_mean for layer in model.expandable())
    instruction = model.base.text_encoder.encode(["task 1"])[0]
    torch.testing.assert_close(text.input_mean, instruction)
    save_base(ClarePolicy(tiny_base(text_encoder="hashed"), small_config()), tmp_path / "base")
    stage = save_stage(model, 1, tmp_path / "stage-1")
    tensors = load_file(str(stage / STAGE_WEIGHTS))
    older = {k: v for k, v in tensors.items() if not k.endswith((".input_mean", ".input_count"))}
    assert len(older) < len(tensors)
    save_file(older, str(stage / STAGE_WEIGHTS))
    loaded = load_version(tmp_path / "base", [stage])
    assert not any(layer.discriminator_of(1).has_input_mean for layer in loaded.expandable())
    state = loaded.state_dict()
    assert all(torch.equal(state[k], v) for k, v in older.items())
    save_file({k: v for k, v in older.items() if not k.endswith(".error_mean")}, str(stage / STAGE_WEIGHTS))
    with pytest.raises(CheckpointError, match="does not match its manifest"):
        load_version(tmp_path / "base", [stage])


# expansion rule ----------------------------------------------------------------------------------
def evidence(z: list[float], errors: list[float], links: list[int], adapters: int) -> LayerEvidence:
    return LayerEvidence(z, errors, links, adapters)


def test_first_stage_expands_every_layer() -> None:
    plans = plan_expansion(1, {n: evidence([], [], [], 0) for n in ("a", "b", "c")}, gamma=2.5)
    assert all(p.expand and p.link == 0 for p in plans.values())


def test_all_z_scores_above_gamma_gives_a_new_adapter() -> None:
    plans = plan_expansion(3, {"a": evidence([3.0, 9.0], [1.0, 0.5], [0, 1], 2)}, gamma=2.5)
    assert plans["a"].expand and plans["a"].link == 2


def test_one_z_score_below_gamma_links_to_lowest_error_discriminator() -> None:
    # discriminator 1 has the low z-score, discriminator 2 the lowest mean error (Eq. 7 uses errors)
    layers = {
        "shallow": evidence([5.0, 5.0, 5.0], [2.0, 2.0, 2.0], [0, 1, 1], 2),
        "deep": evidence([4.0, 1.0, 3.0], [0.9, 0.8, 0.3], [0, 0, 2], 3),
    }
    plans = plan_expansion(4, layers, gamma=2.5)
    assert plans["shallow"].expand and plans["shallow"].link == 2
    assert not plans["deep"].expand and plans["deep"].link == 2


def test_nothing_expanded_expands_the_shallowest_layer() -> None:
    layers = {
        "first": evidence([0.1, 4.0], [0.2, 0.1], [0, 1], 2),
        "second": evidence([-1.0, 0.0], [0.5, 0.4], [0, 0], 1),
    }
    plans = plan_expansion(3, layers, gamma=2.5)
    assert plans["first"].expand and plans["first"].link == 2  # re-linked to the new adapter
    assert not plans["second"].expand and plans["second"].link == 0


def test_a_constant_input_layer_is_not_the_one_forced_to_expand() -> None:
    layers = {
        "text": LayerEvidence([0.1], [0.2], [0], 1, near_constant=True),
        "state": LayerEvidence([0.3], [0.5], [0], 1),
        "cond": LayerEvidence([0.2], [0.5], [0], 1),
    }
    plans = plan_expansion(2, layers, gamma=2.5)
    assert [name for name, plan in plans.items() if plan.expand] == ["state"]
    assert "varying" in plans["state"].reason
    every = {name: LayerEvidence([0.1], [0.2], [0], 1, near_constant=True) for name in ("a", "b")}
    assert plan_expansion(2, every, gamma=2.5)["a"].expand  # all constant: the shallowest still


def test_expansion_rejects_inconsistent_evidence() -> None:
    with pytest.raises(ValueError, match="differ in length"):
        plan_expansion(2, {"a": evidence([1.0], [1.0, 2.0], [0], 1)}, gamma=1.0)


# stage record ------------------------------------------------------------------------------------
def test_stage_record_round_trip_is_json() -> None:
    from clare.continual import LayerRecord

    layer = LayerRecord("proj_state", [3.1], [0.4], True, "all", 1, 1, [0, 1], 100, 50, 0.2, 0.3, 0.05)
    record = StageRecord(2, ["task 1"], 160, [layer], {"adapters": 1.5}, 0.7)
    data = json.loads(json.dumps(record.to_dict()))
    assert data["adapters_added"] == 1 and data["parameters_added"] == 150
    assert StageRecord.from_dict(data) == record
    with pytest.raises(ValueError, match="missing"):
        StageRecord.from_dict({"stage": 1})


# routing -----------------------------------------------------------------------------------------
def test_without_stages_the_model_is_the_base() -> None:
    model = ClarePolicy(tiny_base(), small_config())
    batch = mixed_batch()
    chunk, report = model.predict_with_routing(batch, seed=3)
    assert torch.equal(chunk, tiny_base().predict_action_chunk(batch, seed=3))
    assert report.sample(0)["novelty"] is None
    assert all(v["adapter"] is None for v in report.sample(0)["layers"].values())


@pytest.mark.parametrize("kind", ["projections_adaln", "decoder"])  # decoder: token inputs (B, H, d)
def test_batched_routing_equals_a_per_sample_loop(kind: str) -> None:
    model = grown_model(6, kind=kind)
    batch = mixed_batch(16)
    with model.capturing() as captured:
        chunk, report = model.predict_with_routing(batch, seed=5)
    chosen = report.adapters()
    assert any(len(torch.unique(a)) > 1 for a in chosen.values()), "the test needs mixed choices"
    for i in range(16):
        route = {name: int(a[i]) for name, a in chosen.items()}
        # each layer alone, on this sample's input, picks what the batch picked for it
        assert {
            name: int(model.layer(name).decide(x[0][i : i + 1]).adapter[0]) for name, x in captured.items()
        } == route
        # the grouped adapters give what this sample's adapters give when run on the whole batch
        with model.forced_routing(route):
            forced = model.predict_action_chunk(batch, seed=5)
        torch.testing.assert_close(chunk[i], forced[i], rtol=1e-5, atol=1e-5)
        if (
            kind == "projections_adaln"
        ):  # these layers do not see the noise, so the whole model runs alone too
            single = {
                "observation.state": batch["observation.state"][i : i + 1],
                "task": batch["task"][i : i + 1],
            }
            _, alone = model.predict_with_routing(single, seed=5)
            assert {name: int(a[0]) for name, a in alone.adapters().items()} == route


def test_routing_is_decided_once_per_observation(monkeypatch: pytest.MonkeyPatch) -> None:
    model = grown_model(3)
    calls = {"n": 0}
    original = StackedDiscriminators.scores

    def counting(self, x):
        calls["n"] += 1
        return original(self, x)

    monkeypatch.setattr(StackedDiscriminators, "scores", counting)
    batch = mixed_batch(8)
    model.predict_action_chunk(batch, seed=0, num_inference_steps=7)
    adaln = sum("adaln" in name for name in model.layer_names)
    assert calls["n"] == len(model.layer_names) - adaln + 1  # the AdaLN layers score in one call
    calls["n"] = 0
    with torch.no_grad():  # no session, one velocity call per step: every call of a layer routes
        obs = model.base.encode_observation(batch)
        noisy = torch.zeros(8, model.base.config.chunk_size, model.base.config.schema.action_dim)
        for k in range(7):
            model.base.velocity(noisy, torch.full((8,), k / 7), obs)
    assert calls["n"] == len(model.layer_names) - adaln + 7 * adaln


def test_report_sample_is_json_ready_with_consistent_choices() -> None:
    model = grown_model(4)
    _, report = model.predict_with_routing(mixed_batch(8), seed=0)
    sample = json.loads(json.dumps(report.sample(3)))
    assert set(sample["layers"]) == set(model.layer_names)
    for name, entry in sample["layers"].items():
        layer = model.layer(name)
        assert len(entry["errors"]) == 4
        assert entry["discriminator"] == int(np.argmin(entry["errors"]))
        assert entry["adapter"] == layer.links[entry["discriminator"]]
    # synthetic statistics: std in [0.5, 1.5] and mean in [0, 3], so the 0.5 x mean floor is in play
    familiar = {
        n: min(
            (e - float(d.error_mean)) / max(float(d.error_std), 0.5 * float(d.error_mean))
            for e, d in zip(v["errors"], model.layer(n).discriminators, strict=True)
        )
        for n, v in sample["layers"].items()
    }
    # the frames' evidence is the layers that read the observation alone: here the state's projection
    observed = [z for n, z in familiar.items() if model.layer(n).observation_only]
    assert len(observed) == 1 and max(familiar.values()) != observed[0]  # premise: the others differ
    middle = float(np.sort(observed)[(len(observed) - 1) // 2])
    expected = math.tanh(math.atanh(0.5) * max(0.0, middle) / 20.0)  # 0.5 at z = 20
    assert sample["novelty"] == pytest.approx(expected, rel=1e-4)
    assert all(0.0 <= float(v) <= 1.0 for v in report.novelty())
    with pytest.raises(IndexError):
        report.sample(8)
    # every decision, a shared group's too, describes its layer as novelty reads it
    for name, decision in report.layers.items():
        assert decision.observation_only == model.layer(name).observation_only
        assert (decision.inputs is not None) == decision.near_constant


def test_oracle_routing_uses_each_samples_stage_links() -> None:
    model = grown_model(4)
    stages = torch.tensor([1, 2, 3, 4, 4, 3, 2, 1])
    with model.oracle_routing(stages):
        _, report = model.predict_with_routing(mixed_batch(8), seed=0)
    for name, adapters in report.adapters().items():
        assert adapters.tolist() == [model.layer(name).links[s - 1] for s in stages.tolist()]
    with model.oracle_routing(torch.tensor([9] * 8)), pytest.raises(ValueError, match="oracle routing"):
        model.predict_action_chunk(mixed_batch(8))


def test_forced_routing_checks_its_links() -> None:
    model = grown_model(2)
    with pytest.raises(ValueError, match="exactly the layers"), model.forced_routing({"proj_state": 0}):
        pass
    links = {name: 7 for name in model.layer_names}
    with pytest.raises(ValueError, match="has no adapter 7"), model.forced_routing(links):
        pass


def test_routing_modes_and_sessions_are_per_thread() -> None:
    model = grown_model(4)
    batch = mixed_batch(8)
    expected_chunk, expected = model.predict_with_routing(batch, seed=2)
    results: dict = {}

    def other_thread() -> None:  # neither the forced mode nor the open session here reach it
        results["chunk"], results["report"] = model.predict_with_routing(batch, seed=2)

    links = {name: 0 for name in model.layer_names}
    with model.forced_routing(links), model.routing_session():
        worker = threading.Thread(target=other_thread)
        worker.start()
        worker.join()
    assert torch.equal(results["chunk"], expected_chunk)
    assert all(torch.equal(results["report"].adapters()[k], v) for k, v in expected.adapters().items())


def test_a_deep_copy_routes_and_grows_on_its_own() -> None:
    model = grown_model(3)
    twin = copy.deepcopy(model)
    batch = mixed_batch(8)
    assert torch.equal(twin.predict_action_chunk(batch, seed=1), model.predict_action_chunk(batch, seed=1))
    synthesize_stage(twin, {twin.layer_names[0]: True}, torch.Generator().manual_seed(5))
    assert twin.num_stages == 4 and model.num_stages == 3
    assert len(model.layer(model.layer_names[0]).discriminators) == 3


def test_select_action_replays_one_routed_chunk() -> None:
    model = grown_model(3)
    batch = mixed_batch(4)
    model.reset()
    actions = torch.stack([model.select_action(batch, seed=4) for _ in range(4)], 1)
    torch.testing.assert_close(actions, model.predict_action_chunk(batch, seed=4)[:, :4], rtol=0, atol=0)


def test_shrink_removes_exactly_the_last_stage() -> None:
    model = grown_model(3)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    links = [list(layer.links) for layer in model.expandable()]
    synthesize_stage(model, {model.layer_names[0]: True}, torch.Generator().manual_seed(9))
    model.shrink(4)
    after = model.state_dict()
    assert set(after) == set(before) and all(torch.equal(after[k], v) for k, v in before.items())
    assert [layer.links for layer in model.expandable()] == links and model.num_stages == 3
    with pytest.raises(ValueError, match="only the last stage"):
        model.shrink(1)


# run_stage input checks --------------------------------------------------------------------------
def test_run_stage_rejects_a_foreign_schema_and_structural_changes() -> None:
    model = ClarePolicy(tiny_base(), small_config())
    other = task_dataset(0)
    foreign = EpisodeDataset(FeatureSchema(state_dim=4, action_dim=3), other.episodes)
    with pytest.raises(Exception, match="action has shape"):
        run_stage(model, foreign)
    with pytest.raises(ValueError, match="structural fields"):
        run_stage(model, other, small_config(adapter_width=8))
    assert model.num_stages == 0


def test_a_failed_stage_leaves_the_model_as_it_was() -> None:
    model = grown_model(1)
    before = {k: v.clone() for k, v in model.state_dict().items()}

    def fail(phase: str, step: int, total: int, loss: float) -> None:
        if phase == "adapters" and step == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_stage(model, task_dataset(1), small_config(adapter_steps=5), progress=fail)
    after = model.state_dict()
    assert model.num_stages == 1 and set(after) == set(before)
    assert all(torch.equal(after[k], v) for k, v in before.items())


def test_tqdm_progress_follows_the_phases(capsys: pytest.CaptureFixture[str]) -> None:
    from clare.progress import TqdmProgress

    progress = TqdmProgress("stage 1")
    for step in range(1, 4):
        progress("adapters", step, 3, 0.5 / step)
    progress("discriminators", 1, 2, float("nan"))
    assert progress._phase == "discriminators"
    progress("discriminators", 2, 2, 0.1)
    assert progress._bar is None
    err = capsys.readouterr().err
    assert "stage 1 adapters" in err and "3/3" in err and "stage 1 discriminators" in err


def test_lora_adapters_learn_a_stage() -> None:
    config = small_config(adapter="lora", adapter_steps=80, discriminator_steps=20)
    model = ClarePolicy(tiny_base(), config)
    losses: list[float] = []
    record = run_stage(
        model,
        task_dataset(2),
        config,
        progress=lambda p, s, t, loss: losses.append(loss) if p == "adapters" else None,
    )
    assert len(losses) == 80 and np.mean(losses[-10:]) < 0.7 * np.mean(losses[:10])
    assert all(type(a).__name__ == "LoRAAdapter" for layer in model.expandable() for a in layer.adapters)
    assert record.layers[0].adapter_parameters == 32 * (4 + 32)  # rank 32: A (32, 4) and B (32, 32)


def test_describe_lists_adapters_and_auxiliary_discriminators() -> None:
    model = ClarePolicy(tiny_base(), small_config())
    generator = torch.Generator().manual_seed(0)
    first = model.layer_names[0]
    synthesize_stage(model, {}, generator)  # stage 1: every layer gets its first adapter
    synthesize_stage(model, {first: True}, generator)  # stage 2: only the first layer expands
    info = json.loads(json.dumps(model.describe()))
    assert info["num_stages"] == 2
    shallow, deep = info["layers"][first], info["layers"][model.layer_names[-1]]
    assert [a["stage"] for a in shallow["adapters"]] == [1, 2] and [a["stage"] for a in deep["adapters"]] == [
        1
    ]
    assert [d["auxiliary"] for d in shallow["discriminators"]] == [False, False]
    assert deep["discriminators"][1] == {
        **deep["discriminators"][1],
        "adapter": 0,
        "auxiliary": True,
        "stage": 2,
    }
    stats = model.layer(first).discriminator_of(2)
    assert shallow["discriminators"][1]["error_mean"] == pytest.approx(float(stats.error_mean))
    assert shallow["discriminators"][1]["error_std_effective"] >= shallow["discriminators"][1]["error_std"]


def test_stages_on_token_shaped_layers() -> None:
    config = small_config(layer_kind="decoder", adapter_steps=20, discriminator_steps=20)
    model = ClarePolicy(tiny_base(), config)
    for task in range(2):
        record = run_stage(model, task_dataset(task), config)
    assert len(record.layers) == 4 and all(len(layer.z_scores) == 1 for layer in record.layers)
    assert all(np.isfinite(layer.error_mean) and layer.error_std > 0 for layer in record.layers)
    _, report = model.predict_with_routing(held_out_batch(0, 6), seed=0)
    assert all(len(entry["errors"]) == 2 for entry in report.sample(0)["layers"].values())


def test_a_routed_model_saves_and_loads_every_version(tmp_path: Path) -> None:
    model = ClarePolicy(tiny_base(), small_config())
    save_base(model, tmp_path / "base")
    generator = torch.Generator().manual_seed(3)
    batch = mixed_batch(8)
    dirs, outputs = [], []
    for _ in range(3):
        synthesize_stage(model, {model.layer_names[0]: True}, generator)
        outputs.append(model.predict_action_chunk(batch, seed=1))  # stacks now hold the tensors
        dirs.append(save_stage(model, model.num_stages, tmp_path / f"stage-{model.num_stages}"))
    for n in range(1, 4):
        loaded = load_version(tmp_path / "base", dirs[:n])
        assert torch.equal(loaded.predict_action_chunk(batch, seed=1), outputs[n - 1])


def test_novelty_is_half_at_the_documented_z_and_ignores_constant_layers() -> None:
    from clare.continual.novelty import NOVELTY_Z
    from clare.continual.routing import LayerDecision, novelty

    def decision(z: list[float], constant: bool = False) -> LayerDecision:
        stack = StackedDiscriminators.adopt([Discriminator(2, (2,))])
        stack.error_mean.fill_(1.0)
        stack.error_std.fill_(1.0)
        errors = 1.0 + torch.tensor([z])  # (J=1, B): e = mean + z * std
        return LayerDecision(
            torch.zeros(len(z), dtype=torch.long), 0, errors=errors, stack=stack, near_constant=constant
        )

    scores = novelty([decision([-3.0, 0.0, NOVELTY_Z, 1e6])])
    assert scores.tolist()[:3] == pytest.approx([0.0, 0.0, 0.5]) and 0.99 < float(scores[3]) <= 1.0
    # a constant layer's huge z is left out while a varying layer speaks
    assert novelty([decision([1e4], constant=True), decision([0.0])]).tolist() == [0.0]
    assert float(novelty([decision([1e4], constant=True)])[0]) > 0.99  # unless it is the only one
    # the median of three layers: one layer alone cannot make a frame novel
    assert novelty([decision([50.0]), decision([0.0]), decision([0.0])]).tolist() == [0.0]
    # a configuration's own calibration moves the 0.5 point to its z
    assert novelty([decision([2.5, NOVELTY_Z])], novelty_z=2.5).tolist()[0] == pytest.approx(0.5)


def test_a_stage_far_outside_the_pre_training_data_or_with_a_spread_out_discriminator_warns() -> None:
    from clare.continual.record import INPUT_RANGE_BOUND, LayerRecord, StageRecord, stage_warnings

    def layer(name: str, mean: float, std: float) -> LayerRecord:
        return LayerRecord(name, [], [], True, "first stage", 0, 0, [0], 10, 10, 0.1, mean, std)

    layers = [layer("proj_state", 8.0, 837.0), layer("proj_cond", 1.0, 0.5)]
    warnings = stage_warnings(layers, [0.5, INPUT_RANGE_BOUND + 1, 1000.0])
    assert [(w.kind, w.dimension, w.layer) for w in warnings] == [
        ("input_out_of_range", 1, None),
        ("input_out_of_range", 2, None),
        ("error_spread", None, "proj_state"),
    ]
    assert "1e+03 pre-training standard deviations" in warnings[1].message
    assert stage_warnings(layers[1:], [0.5, INPUT_RANGE_BOUND]) == []
    record = StageRecord(1, ["t"], 10, layers, warnings=warnings)
    assert StageRecord.from_dict(record.to_dict()) == record
    older = {k: v for k, v in record.to_dict().items() if k != "warnings"}  # records before warnings
    assert StageRecord.from_dict(older).warnings == []


def test_an_instruction_far_from_the_frames_stages_own_registers_as_novel() -> None:
    """Familiar frames (z 0 at every varying layer, routed to stage 2) with instructions at several
    distances from stage 2's: the text layer's discriminator of stage 2 says how far; a rewording
    stays below the threshold, another task's instruction reaches it, and the layer's std of about 0
    (one instruction a stage) never enters the score."""
    from clare.continual.novelty import NOVELTY_Z
    from clare.continual.routing import LayerDecision, combined_z, novelty

    def layer(errors: list[list[float]], constant: bool) -> LayerDecision:
        stack = StackedDiscriminators.adopt([Discriminator(2, (2,)), Discriminator(2, (2,))])
        stack.error_mean.copy_(torch.tensor([0.01, 0.02]))
        stack.error_std.copy_(torch.tensor([0.0, 0.0]) if constant else torch.tensor([1.0, 1.0]))
        table = torch.tensor(errors)
        return LayerDecision(
            torch.zeros(table.shape[1], dtype=torch.long), 0, discriminator=table.argmin(0),
            errors=table, stack=stack, near_constant=constant,
        )  # fmt: skip

    frames = layer([[5.0, 5.0, 5.0], [0.02, 0.02, 0.02]], constant=False)  # stage 2 fits, z = 0
    # distances of the instruction from stage 2's: a rewording (0.3), exactly 1.0, another task's (1.6);
    # stage 1's instruction lies nearer to the first (0.2), which must not decide: the frames chose 2
    words = layer([[0.2, 1.5, 1.5], [0.32, 1.02, 1.62]], constant=True)
    scores = novelty([frames, words], novelty_z=2.5, distance=1.0)
    assert float(scores[0]) < 0.5 and float(scores[1]) == pytest.approx(0.5) and float(scores[2]) > 0.5
    assert novelty([frames, words], novelty_z=2.5, distance=None).tolist() == [0.0, 0.0, 0.0]
    # the larger of the two kinds of evidence decides: unfamiliar frames (z 3 at stage 2) with a rewording
    odd = layer([[5.0, 5.0, 5.0], [3.02, 3.02, 3.02]], constant=False)
    combined = combined_z([odd, words], novelty_z=2.5, distance=1.0)
    torch.testing.assert_close(combined, torch.tensor([3.0, 3.0, 4.0]))
    assert float(novelty([frames], novelty_z=NOVELTY_Z, distance=1.0)[0]) == 0.0  # no instruction layer
    # a layer downstream of the instruction (the conditioning) moves with a rewording: where a layer
    # reads the observation alone, the frames' evidence is that layer's, so the words count once
    state = layer([[5.0, 5.0, 5.0], [0.02, 0.02, 0.02]], constant=False)
    state.observation_only = True
    torch.testing.assert_close(
        combined_z([state, odd, words], novelty_z=2.5, distance=1.0), torch.tensor([0.75, 2.5, 4.0])
    )


def test_the_instruction_is_read_as_its_exact_distance_to_the_stages_recorded_instruction() -> None:
    """Where the frames' stage recorded its input mean (its instruction), the instruction's evidence is
    the distance to it, not the reconstruction error: an autoencoder that learned one point partly
    reconstructs its neighbours, so its error understates how far a rewording or another task lies.
    A stage saved before means were recorded falls back to the error, per sample."""
    from clare.continual.routing import LayerDecision, instruction_z, route

    d1, d2 = Discriminator(3, (2,)), Discriminator(3, (2,))
    d1.set_statistics(torch.tensor([0.01, 0.01]), torch.tensor([[1.0, 0.0, 0.0]]).expand(2, 3))
    d2.set_statistics(torch.tensor([0.02, 0.02]), torch.tensor([[0.0, 1.0, 0.0]]).expand(2, 3))
    stack = StackedDiscriminators.adopt([d1, d2])
    x = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.6, 0.8], [0.0, -1.0, 0.0]])  # 0, ~0.89 and 2.0 from stage 2
    words = route(stack, torch.tensor([0, 1]), x, 0.5, near_constant=True)
    assert words.inputs is x  # kept for the distance: a near-constant layer's input is one instruction
    frames = LayerDecision(
        torch.zeros(3, dtype=torch.long), 0, discriminator=torch.ones(3, dtype=torch.long),
        errors=torch.tensor([[5.0] * 3, [0.0] * 3]), stack=stack, near_constant=False,
    )  # fmt: skip
    distance = (x - torch.tensor([0.0, 1.0, 0.0])).norm(dim=1)
    z = instruction_z([frames, words], novelty_z=2.5, distance=0.5)
    torch.testing.assert_close(z, distance * (2.5 / 0.5))
    approximate = words.errors[1] - stack.error_mean[1]
    assert not torch.allclose(approximate, distance)  # the premise: the error is not the distance
    # stage 2 saved by an older release: no recorded mean, so its error above its typical one stands in
    d2.input_count.zero_()
    stack = StackedDiscriminators.adopt([d1, d2])
    words = route(stack, torch.tensor([0, 1]), x, 0.5, near_constant=True)
    frames.stack = stack
    torch.testing.assert_close(
        instruction_z([frames, words], novelty_z=2.5, distance=0.5), (words.errors[1] - 0.02) * 5.0
    )


def test_a_models_novelty_score_uses_its_configurations_calibration() -> None:
    """The act answer's novelty is squashed at the model's ``novelty_z``, not the module default."""
    scores = {}
    for novelty_z in (2.5, 20.0):
        model = ClarePolicy(tiny_base(), small_config(novelty_z=novelty_z))
        synthesize_stage(model, {name: True for name in model.layer_names}, torch.Generator().manual_seed(4))
        _, report = model.predict_with_routing(mixed_batch(8), seed=0)
        z = report.combined_z()
        assert z is not None and bool((z > 0).any())  # the premise: some frames lie above the stage
        expected = torch.tanh(z.clamp_min(0.0) * math.atanh(0.5) / novelty_z)
        assert torch.allclose(report.novelty(), expected)
        scores[novelty_z] = report.novelty()
    assert bool((scores[2.5] > scores[20.0]).any())


def test_the_small_default_grows_a_stage_by_at_most_three_percent_of_the_small_base() -> None:
    """The budget the default was chosen under (docs/results/ablation_cw5/): a stage in which every
    expandable layer expands adds adapters and discriminators worth at most 3% of the base."""
    from clare.policy import FlowMatchingPolicy, PolicyConfig

    base = FlowMatchingPolicy(PolicyConfig.preset("small", FeatureSchema(39, 4), text_encoder="hashed"))
    size = base.num_parameters()
    config = ClareConfig.preset("small")
    model = ClarePolicy(base, config)
    for layer in model.expandable():
        layer.add_stage(1, expand=True, link=0)
    added = sum(a + d for a, d in model.stage_parameters(1).values())
    assert 0 < added <= 0.03 * size, f"{added} parameters per stage, {100 * added / size:.2f}% of the base"


def test_layers_that_read_one_input_route_in_one_call_as_they_would_alone(monkeypatch) -> None:
    """The AdaLN modulations route together (clare.continual.shared_routing): the same chunk, choices
    and errors as routing each alone, in fewer discriminator calls, and never from stale weights."""
    from clare.continual.routing import SessionShare

    model = ClarePolicy(tiny_base(), small_config())
    adaln = [name for name in model.layer_names if name.endswith(".adaln")]
    assert len(adaln) > 1 and [group.layers for group in model.groups] == [
        [model.layer(name) for name in adaln]
    ]
    generator = torch.Generator().manual_seed(5)
    for _ in range(3):
        synthesize_stage(
            model, {name: bool(torch.rand((), generator=generator) < 0.5) for name in adaln}, generator
        )
    batch = mixed_batch(8)
    calls = []
    real_errors = StackedDiscriminators.scores
    monkeypatch.setattr(
        StackedDiscriminators, "scores", lambda self, x: calls.append(1) or real_errors(self, x)
    )

    group = model.groups[0]

    def routed(grouped: bool) -> tuple[torch.Tensor, dict]:
        for layer in model.expandable():
            layer.__dict__["group"] = group if grouped and layer.name in adaln else None
            layer.forget_stack()  # each stacks its discriminators again, alone or through the group
        group.invalidate()
        saved, model.groups = model.groups, (model.groups if grouped else [])
        calls.clear()
        chunk, report = model.predict_with_routing(batch, seed=3)
        model.groups = saved
        return chunk, {name: (d.discriminator, d.errors) for name, d in report.layers.items()}

    alone_chunk, alone = routed(False)
    alone_calls = len(calls)
    together_chunk, together = routed(True)
    assert len(calls) == alone_calls - len(adaln) + 1
    assert torch.equal(alone_chunk, together_chunk)
    for name, (chosen, errors) in alone.items():
        assert torch.equal(together[name][0], chosen) and torch.allclose(together[name][1], errors)
    # a discriminator changed in place (training, loading) is seen at once, not a cached copy's
    before = together[adaln[-1]][1]
    with torch.no_grad():
        model.layer(adaln[-1]).discriminator_of(1).linears[0].weight.mul_(3.0)
    alone_chunk, alone = routed(False)
    together_chunk, together = routed(True)
    assert torch.allclose(together[adaln[-1]][1], alone[adaln[-1]][1])
    assert not torch.allclose(together[adaln[-1]][1], before)
    # another input than the group scored: that layer routes alone
    share = SessionShare()
    x = torch.randn(4, group.layers[0].in_features)
    first = group.decide(group.layers[0], x, share)
    assert first is not None and group.decide(group.layers[1], x + 1.0, share) is None
