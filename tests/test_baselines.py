"""Baselines on tiny synthetic data: each one's defining property, checked directly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clare.baselines import (
    METHODS,
    REGISTRY,
    ClareMethod,
    ContinualMethod,
    ElasticWeightConsolidation,
    ExperienceReplay,
    LoRAAdapters,
    MethodSettings,
    OracleChunks,
    PackNet,
    SeqFFT,
    SeqLoRA,
    TrainSettings,
    canonical_name,
    make_method,
    method_label,
)
from clare.baselines.base import merge_batches
from clare.baselines.registry import register
from clare.continual import ClareConfig
from clare.data import Episode, EpisodeDataset, FeatureSchema
from clare.data.frames import ActionChunkFrames
from clare.policy import FlowMatchingPolicy, NormalizationStats, PolicyConfig
from clare.sim.rollout import padded

SCHEMA = FeatureSchema(state_dim=6, action_dim=3)
TASK_A = "press the red button"
TASK_B = "open the green drawer"


def task_dataset(task: str, offset: float, seed: int, episodes: int = 3, length: int = 12) -> EpisodeDataset:
    """Actions that depend on the state differently per task, so the tasks conflict."""
    rng = np.random.default_rng(seed)
    items = []
    for _ in range(episodes):
        state = rng.normal(size=(length, SCHEMA.state_dim)).astype(np.float32)
        action = np.tanh(state[:, :3] * (1 if offset > 0 else -1) + offset).astype(np.float32)
        items.append(Episode(task=task, state=state, action=action))
    return EpisodeDataset(SCHEMA, items, fps=20)


@pytest.fixture
def data() -> tuple[EpisodeDataset, EpisodeDataset]:
    return task_dataset(TASK_A, 0.5, 1), task_dataset(TASK_B, -0.5, 2)


def tiny_policy(data: tuple[EpisodeDataset, EpisodeDataset]) -> FlowMatchingPolicy:
    torch.manual_seed(0)
    config = PolicyConfig.preset(
        "tiny",
        SCHEMA,
        dim=32,
        num_layers=2,
        num_heads=2,
        chunk_size=4,
        n_action_steps=2,
        text_encoder="hashed",
        text_dim=32,
    )
    policy = FlowMatchingPolicy(config, NormalizationStats.from_dataset(list(data)))
    # adaLN-Zero starts as the identity; give it weights so every layer matters in these tests.
    with torch.no_grad():
        for block in policy.decoder.blocks:
            block.adaln.weight.normal_(0.0, 0.02)
    return policy.eval()


def observation(dataset: EpisodeDataset, size: int = 6) -> dict:
    batch = ActionChunkFrames(dataset, 4).batch(np.arange(size))
    return {key: value for key, value in batch.items() if key not in ("action", "action_is_pad")}


def flow_loss(policy: FlowMatchingPolicy, dataset: EpisodeDataset) -> float:
    frames = ActionChunkFrames(dataset, policy.config.chunk_size)
    generator = torch.Generator().manual_seed(123)
    with torch.no_grad():
        return float(policy(frames.batch(np.arange(len(frames))), generator=generator)[0])


SETTINGS = TrainSettings(steps=25, batch_size=8, lr=1e-3, seed=0)


def run_settings(steps: int = 2, seed: int = 0, **options) -> MethodSettings:
    return MethodSettings(steps=steps, seed=seed, batch_size=4, **options)


def test_every_method_builds_and_follows_the_protocol(data) -> None:
    for name in METHODS:
        method = make_method(name, tiny_policy(data), run_settings())
        assert isinstance(method, ContinualMethod)
        assert method.name == name
        assert method.base_parameters() == tiny_policy(data).num_parameters()
    with pytest.raises(ValueError, match="unknown method 'gem'"):
        make_method("gem", tiny_policy(data), run_settings())
    with pytest.raises(ValueError, match="replay-episodes applies to er_bounded only"):
        make_method("er", tiny_policy(data), run_settings(replay_episodes=1))
    with pytest.raises(ValueError, match="apply to clare only"):
        make_method("seqfft", tiny_policy(data), run_settings(clare={"gamma": 1.0}))
    with pytest.raises(ValueError, match="steps"):
        TrainSettings(steps=0)


def test_methods_are_registered_by_name_once() -> None:
    assert tuple(REGISTRY) == METHODS
    assert {"clare", "er", "er_bounded", "seqfft", "per_task_ref", "zero_shot"} <= set(METHODS)
    assert canonical_name("per_task_ft") == "per_task_ref"  # older results files
    assert (
        method_label("er_bounded", 1) == "er_bounded_1" and method_label("er_bounded", None) == "er_bounded_5"
    )
    assert method_label("er", None) == "er"
    with pytest.raises(ValueError, match="registered twice"):
        register("er", "again")(lambda base, run: None)


def test_seqfft_learns_the_stage_and_adds_nothing(data) -> None:
    method = SeqFFT(tiny_policy(data), SETTINGS)
    before = flow_loss(method.policy, data[0])
    info = method.learn_stage(data[0], 1)
    assert flow_loss(method.policy, data[0]) < before
    assert info["params_added"] == 0
    assert info["params_trained"] == method.policy.num_parameters()
    assert method.policy.num_parameters() == method.base_parameters()


def test_merge_batches_joins_tensors_and_instructions(data) -> None:
    a = ActionChunkFrames(data[0], 4).batch([0, 1])
    b = ActionChunkFrames(data[1], 4).batch([0, 1, 2])
    merged = merge_batches(a, b)
    assert merged["observation.state"].shape == (5, SCHEMA.state_dim)
    assert merged["task"] == [TASK_A] * 2 + [TASK_B] * 3
    with pytest.raises(ValueError, match="different keys"):
        merge_batches(a, {"task": []})


def test_er_batches_are_half_replayed_from_earlier_stages(data) -> None:
    method = ExperienceReplay(tiny_policy(data), TrainSettings(steps=4, batch_size=8, seed=0))
    seen: list[list[str]] = []
    method.policy.register_forward_pre_hook(lambda module, args: seen.append(list(args[0]["task"])))
    method.learn_stage(data[0], 1)
    assert seen and all(tasks == [TASK_A] * 8 for tasks in seen)
    seen.clear()
    info = method.learn_stage(data[1], 2)
    assert len(seen) == 4
    for tasks in seen:
        assert tasks.count(TASK_B) == 4 and tasks.count(TASK_A) == 4
    assert info["replay_episodes"] == len(data[0].episodes) + len(data[1].episodes)


def test_seqlora_merge_gives_the_unmerged_outputs(data) -> None:
    policy = tiny_policy(data)
    batch = observation(data[0])
    original = policy.predict_action_chunk(batch, seed=0)
    adapters = LoRAAdapters(policy, rank=4, alpha=8.0)
    assert "decoder.blocks.0.attn.q" in adapters.layers and "decoder.blocks.1.adaln" in adapters.layers
    assert "proj_state" in adapters.layers and "decoder.blocks.0.ffn.fc2" in adapters.layers
    with torch.no_grad():
        for p in adapters.parameters():
            p.normal_(0.0, 0.1)
    unmerged = policy.predict_action_chunk(batch, seed=0)
    assert not torch.allclose(unmerged, original, atol=1e-4)
    adapters.merge()
    merged = policy.predict_action_chunk(batch, seed=0)
    torch.testing.assert_close(merged, unmerged, atol=1e-4, rtol=1e-4)
    assert all(not layer._forward_hooks for layer in adapters.layers.values())


def test_seqlora_stage_trains_only_the_branches_and_keeps_the_shape(data) -> None:
    method = SeqLoRA(tiny_policy(data), SETTINGS, rank=4)
    before = {k: v.clone() for k, v in method.policy.state_dict().items()}
    loss_before = flow_loss(method.policy, data[0])
    info = method.learn_stage(data[0], 1)
    after = method.policy.state_dict()
    assert set(after) == set(before)
    assert flow_loss(method.policy, data[0]) < loss_before
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert changed and all(k.endswith("weight") for k in changed)  # merged deltas, biases untouched
    assert info["params_added"] == 0 and 0 < info["params_trained"] < method.policy.num_parameters()


def test_packnet_frozen_weights_never_change_in_later_stages(data) -> None:
    method = PackNet(tiny_policy(data), SETTINGS, keep_fraction=0.25)
    method.learn_stage(data[0], 1)
    owned = [mask.clone() for mask in method.frozen]
    values = [p.detach().clone() for p in method.params]
    matrices = [i for i, p in enumerate(method.params) if p.ndim >= 2]
    kept = sum(int(owned[i].sum()) for i in matrices) / sum(owned[i].numel() for i in matrices)
    assert kept == pytest.approx(0.25, abs=0.01)
    for i in matrices:  # pruned weights are zero and free again
        assert bool((values[i][~owned[i]] == 0).all())
    method.learn_stage(data[1], 2)
    for p, mask, value in zip(method.params, owned, values, strict=True):
        assert torch.equal(p.detach()[mask], value[mask])
    assert any(not torch.equal(p.detach(), value) for p, value in zip(method.params, values, strict=True))
    second = sum(int(method.frozen[i].sum()) for i in matrices) / sum(owned[i].numel() for i in matrices)
    assert second == pytest.approx(0.25 + 0.75 * 0.25, abs=0.01)


def test_ewc_penalty_is_zero_at_the_anchor_and_grows_quadratically(data) -> None:
    method = ElasticWeightConsolidation(tiny_policy(data), SETTINGS, lam=10.0, fisher_batches=4)
    assert float(method.penalty().detach()) == 0.0
    method.learn_stage(data[0], 1)
    assert all(bool((f >= 0).all()) for f in method.fisher)
    assert sum(float(f.sum()) for f in method.fisher) > 0
    assert float(method.penalty().detach()) == 0.0
    direction = [torch.randn_like(p) for p in method.params]
    penalties = []
    for scale in (0.01, 0.02):
        with torch.no_grad():
            for p, a, d in zip(method.params, method.anchor, direction, strict=True):
                p.copy_(a + scale * d)
        penalties.append(float(method.penalty().detach()))
    assert penalties[0] > 0
    assert penalties[1] / penalties[0] == pytest.approx(4.0, rel=1e-3)


def test_ewc_keeps_weights_nearer_the_anchor_than_no_penalty(data) -> None:
    distances = []
    for lam in (0.0, 1e7):
        method = ElasticWeightConsolidation(tiny_policy(data), SETTINGS, lam=lam, fisher_batches=4)
        method.learn_stage(data[0], 1)
        anchor = [a.clone() for a in method.anchor]
        method.learn_stage(data[1], 2)
        distances.append(
            sum(float((p.detach() - a).pow(2).sum()) for p, a in zip(method.params, anchor, strict=True))
        )
    assert distances[1] < 0.5 * distances[0]


def test_clare_method_routes_and_scores_its_routing(data) -> None:
    config = ClareConfig(
        adapter_width=16, discriminator_hidden=(8, 4, 8), adapter_steps=20, discriminator_steps=60
    )
    method = ClareMethod(tiny_policy(data), config)
    infos = [method.learn_stage(data[0], 1), method.learn_stage(data[1], 2)]
    assert infos[0]["params_added"] > 0 and infos[0]["adapters_added"] == len(method.model.layer_names)
    with pytest.raises(ValueError, match="next CLARE stage is 3"):
        method.learn_stage(data[0], 1)
    provider = method.chunk_provider()
    batches = [observation(data[0]), observation(data[1]), observation(task_dataset("unseen task", 0.1, 9))]
    noise = list(range(6))
    expected_correct = 0
    expected_layer = dict.fromkeys(method.model.layer_names, 0)
    for stage, batch in enumerate(batches, 1):
        chunk = provider(batch, noise)
        assert chunk.shape == (6, 4, SCHEMA.action_dim)
        if stage <= 2:
            _, report = method.model.predict_with_routing(batch, seeds=noise)
            links = method.model.stage_links(stage)
            agree = torch.ones(6, dtype=torch.bool)
            for name, adapters in report.adapters().items():
                agree &= adapters == links[name]
                expected_layer[name] += int((adapters == links[name]).sum())
            expected_correct += int(agree.sum())
    assert provider.total == 12  # the unseen task's observations are not scored
    assert provider.correct == expected_correct
    assert provider.routing_accuracy == expected_correct / 12
    assert provider.layer_accuracy == {name: count / 12 for name, count in expected_layer.items()}
    assert min(provider.layer_accuracy.values()) >= provider.routing_accuracy

    def predict(rows: dict, seeds: list[int]) -> torch.Tensor:
        return method.model.predict_action_chunk(rows, seeds=seeds)

    oracle = method.oracle_provider()
    for stage, batch in enumerate(batches[:2], 1):
        with method.model.forced_routing(method.model.stage_links(stage)):
            forced = padded(predict, batch, noise)[:6]  # providers compute on at least MIN_ROWS rows
        assert torch.equal(oracle(batch, noise), forced)
    with pytest.raises(ValueError, match="no stage learned"):
        oracle(batches[2], noise)
    swapped = OracleChunks(method.model, {TASK_A: 2, TASK_B: 1})  # the router's choice overruled
    with method.model.forced_routing(method.model.stage_links(2)):
        forced = padded(predict, batches[0], noise)[:6]
    assert torch.equal(swapped(batches[0], noise), forced)
    assert not torch.equal(forced, padded(predict, batches[0], noise)[:6])


def test_bounded_replay_keeps_five_episodes_of_each_earlier_stage(data) -> None:
    many = task_dataset(TASK_A, 0.5, 1, episodes=8)
    method = make_method("er_bounded", tiny_policy(data), run_settings())
    assert method.name == "er_bounded" and method.buffer.episodes_per_stage == 5
    method.learn_stage(many, 1)
    info = method.learn_stage(data[1], 2)
    assert info["replay_episodes"] == 5 + len(data[1].episodes)
    one = make_method("er_bounded", tiny_policy(data), run_settings(replay_episodes=1))
    one.learn_stage(many, 1)
    assert one.learn_stage(data[1], 2)["replay_episodes"] == 2  # one of each stage's episodes
    full = make_method("er", tiny_policy(data), run_settings())
    full.learn_stage(many, 1)
    assert len(full.buffer) == 8


def test_zero_shot_never_changes_the_base(data) -> None:
    method = make_method("zero_shot", tiny_policy(data), run_settings())
    before = {k: v.clone() for k, v in method.policy.state_dict().items()}
    info = method.learn_stage(data[0], 1)
    assert info["params_added"] == 0 and info["loss"] is None
    for key, value in method.policy.state_dict().items():
        assert torch.equal(before[key], value), key


def test_the_per_task_reference_starts_every_stage_from_the_base(data) -> None:
    base = tiny_policy(data)
    method = make_method("per_task_ref", tiny_policy(data), run_settings(steps=5))
    assert method.evaluates == "current"
    method.learn_stage(data[0], 1)
    second = method.learn_stage(data[1], 2)
    alone = SeqFFT(base, TrainSettings(steps=5, batch_size=4, lr=1e-4, seed=0))
    alone_info = alone.learn_stage(data[1], 2)  # the same seed as stage 2 of the reference
    assert second["loss"] == pytest.approx(alone_info["loss"])
    for key, value in alone.policy.state_dict().items():
        assert torch.equal(method.policy.state_dict()[key], value), key


@pytest.mark.parametrize("name", [m for m in METHODS if m != "clare"] + ["clare"])
def test_a_saved_method_state_continues_exactly_like_the_method_itself(name: str, data, tmp_path) -> None:
    """learn 1, save, learn 2 == learn 1, save, load into a fresh method, learn 2."""
    overrides = {"discriminator_hidden": [8, 4, 8]} if name == "clare" else {}
    settings = run_settings(steps=4, seed=1, clare=overrides)
    torch.manual_seed(0)
    original = make_method(name, tiny_policy(data), settings)
    original.learn_stage(data[0], 1)
    original.save_state(tmp_path / "state")
    rng = torch.get_rng_state()
    expected = original.learn_stage(data[1], 2)
    resumed = make_method(name, tiny_policy(data), settings)
    resumed.load_state(tmp_path / "state", [data[0]])
    torch.set_rng_state(rng)
    got = resumed.learn_stage(data[1], 2)
    assert got["loss"] == expected["loss"]
    batch = observation(data[0])
    noise = list(range(len(batch["task"])))
    assert torch.equal(original.chunk_provider()(batch, noise), resumed.chunk_provider()(batch, noise)), (
        "the resumed method answers differently"
    )


def test_the_shared_loop_resumes_bit_for_bit_and_restores_requires_grad(data) -> None:
    from clare.baselines.base import FrameSampler
    from clare.finetune import train

    class Every:
        def __init__(self, stop: int | None) -> None:
            self.state, self.stop = None, stop

        def due(self, step: int) -> bool:
            return True

        def save(self, state: dict) -> None:
            self.state = state
            if self.stop is not None and state["step"] == self.stop:
                raise KeyboardInterrupt

        def load(self) -> dict | None:
            return self.state

    settings = TrainSettings(steps=6, batch_size=4, lr=1e-3, seed=5)
    reference = tiny_policy(data)
    frozen = reference.proj_state.weight
    frozen.requires_grad_(False)
    params = [p for p in reference.parameters() if p.requires_grad]
    whole = train(reference, FrameSampler(data[0], 4), params, settings)
    assert not frozen.requires_grad and all(p.requires_grad for p in params)
    interrupted = tiny_policy(data)
    interrupted.proj_state.weight.requires_grad_(False)
    params = [p for p in interrupted.parameters() if p.requires_grad]
    saver = Every(stop=3)
    with pytest.raises(KeyboardInterrupt):
        train(interrupted, FrameSampler(data[0], 4), params, settings, checkpoint=saver)
    saver.stop = None
    fresh = tiny_policy(data)
    fresh.proj_state.weight.requires_grad_(False)
    resumed = train(
        fresh,
        FrameSampler(data[0], 4),
        [p for p in fresh.parameters() if p.requires_grad],
        settings,
        checkpoint=saver,
    )
    assert resumed.resumed_after_step == 3 and resumed.losses == whole.losses
    for key, value in reference.state_dict().items():
        assert torch.equal(fresh.state_dict()[key], value), key
