"""FlowMatchingPolicy: fitting, seeded sampling, checkpoints, the action queue, expandable layers."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from clare.continual import ClareConfig
from clare.continual.config import PLACEMENTS
from clare.continual.policy import target_layers
from clare.data import Episode, EpisodeDataset, FeatureSchema
from clare.data.frames import ActionChunkFrames
from clare.data.schema import STATE, TASK
from clare.policy import FlowMatchingPolicy, NormalizationStats, PolicyConfig
from clare.policy.training import TrainConfig, Trainer

REPO_ROOT = Path(__file__).resolve().parents[1]

HORIZON = 8


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread() -> Iterator[None]:
    """These models are tiny: one thread is as fast, and far faster on a CPU shared with other jobs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def make_dataset(cameras: dict[str, tuple[int, int]] | None = None, episodes: int = 4, length: int = 30):
    """Actions are a fixed smooth function of the state, so a policy can fit them exactly."""
    rng = np.random.default_rng(0)
    weights = rng.normal(size=(4, 2)).astype(np.float32)
    schema = FeatureSchema(4, 2, cameras or {})
    out = []
    for e in range(episodes):
        t = np.arange(length, dtype=np.float32)[:, None] / length
        offset = rng.normal(size=4).astype(np.float32)
        state = (offset + np.concatenate([np.sin(3 * t + e), np.cos(2 * t), t, -t], 1)).astype(np.float32)
        action = (np.tanh(state @ weights) * 2 + 1).astype(np.float32)
        images = {
            cam: rng.integers(0, 256, size=(length, h, w, 3), dtype=np.uint8)
            for cam, (h, w) in schema.cameras.items()
        }
        out.append(Episode(["reach the button", "push the block"][e % 2], state, action, images))
    dataset = EpisodeDataset(schema, out)
    dataset.validate()
    return dataset


def make_policy(dataset: EpisodeDataset, **overrides) -> FlowMatchingPolicy:
    values = {
        "text_encoder": "hashed",
        "dim": 64,
        "num_layers": 2,
        "chunk_size": HORIZON,
        "n_action_steps": 4,
    }
    values.update(overrides)
    config = PolicyConfig.preset("tiny", dataset.schema, **values)
    return FlowMatchingPolicy(config, NormalizationStats.from_dataset(dataset))


def masked_error(policy: FlowMatchingPolicy, frames: ActionChunkFrames) -> float:
    batch = frames.batch(np.arange(len(frames)))
    chunk = policy.predict_action_chunk(batch, seed=0)
    keep = ~batch["action_is_pad"]
    return float((chunk - batch["action"]).abs()[keep].mean())


@pytest.fixture(scope="module")
def trained() -> tuple[FlowMatchingPolicy, ActionChunkFrames, list[float]]:
    torch.manual_seed(0)
    dataset = make_dataset()
    policy = make_policy(dataset)
    frames = ActionChunkFrames(dataset, HORIZON)
    result = Trainer(policy, frames, TrainConfig(steps=500, batch_size=32, lr=1e-3, warmup_steps=20)).run(
        progress=False
    )
    return policy, frames, result.losses


def test_loss_falls_and_tiny_policy_fits_training_frames(trained) -> None:
    policy, frames, losses = trained
    assert np.mean(losses[-20:]) < 0.3 * np.mean(losses[:20])
    batch = frames.batch(np.arange(len(frames)))
    keep = ~batch["action_is_pad"]
    mean_guess = (batch["action"] - batch["action"][keep].mean(0)).abs()[keep].mean()
    error = masked_error(policy, frames)
    # Predicting the mean action is off by ~0.5 here; the trained policy must be within 0.15.
    assert mean_guess > 0.4
    assert error < 0.15


def test_same_seed_same_chunk_and_different_seeds_differ(trained) -> None:
    policy, frames, _ = trained
    batch = frames.batch([0, 5, 17])
    first = policy.predict_action_chunk(batch, seed=7)
    assert first.shape == (3, HORIZON, 2) and first.dtype == torch.float32
    assert torch.equal(first, policy.predict_action_chunk(batch, seed=7))
    assert torch.equal(first, policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(7)))
    other = policy.predict_action_chunk(batch, seed=8)
    assert not torch.equal(first, other)
    # Trained, the chunk depends on the observation far more than on the noise.
    assert (first - other).abs().mean() < 0.5 * (first[0] - first[1]).abs().mean()


def test_checkpoint_round_trip_is_bit_identical(trained, tmp_path: Path) -> None:
    policy, frames, _ = trained
    policy.save_pretrained(tmp_path / "policy")
    assert sorted(p.name for p in (tmp_path / "policy").iterdir()) == ["config.json", "model.safetensors"]
    manifest = json.loads((tmp_path / "policy" / "config.json").read_text())
    assert manifest["schema"] == policy.config.schema.to_dict()
    assert np.allclose(manifest["normalization"]["action_mean"], policy.normalizer.stats.action_mean)
    loaded = FlowMatchingPolicy.from_pretrained(tmp_path / "policy")
    batch = frames.batch(np.arange(20))
    assert torch.equal(policy.predict_action_chunk(batch, seed=3), loaded.predict_action_chunk(batch, seed=3))
    assert loaded.config.to_dict() == policy.config.to_dict()


def test_from_pretrained_names_missing_and_mismatched_files(trained, tmp_path: Path) -> None:
    policy, _, _ = trained
    with pytest.raises(FileNotFoundError, match="config.json"):
        FlowMatchingPolicy.from_pretrained(tmp_path)
    policy.save_pretrained(tmp_path)
    other = make_policy(make_dataset(), dim=32)
    other.save_pretrained(tmp_path / "other")
    (tmp_path / "other" / "config.json").replace(tmp_path / "other" / "kept.json")
    (tmp_path / "config.json").replace(tmp_path / "other" / "config.json")
    with pytest.raises(Exception, match="size mismatch|does not match"):
        FlowMatchingPolicy.from_pretrained(tmp_path / "other")


def test_select_action_queue_and_reset(trained) -> None:
    policy, frames, _ = trained
    policy.reset()
    batch = frames.batch([0, 1])
    chunk = policy.predict_action_chunk(batch, seed=11)
    actions = [policy.select_action(batch, seed=11) for _ in range(4)]
    for i, action in enumerate(actions):
        assert torch.equal(action, chunk[:, i])
    # The fifth call starts a new chunk from the (new) observation.
    later = frames.batch([40, 41])
    assert torch.equal(policy.select_action(later, seed=5), policy.predict_action_chunk(later, seed=5)[:, 0])
    policy.reset()
    assert torch.equal(policy.select_action(batch, seed=11), chunk[:, 0])
    policy.reset()


def test_bad_batches_are_named() -> None:
    dataset = make_dataset({"front": (16, 16)})
    policy = make_policy(dataset)
    batch = ActionChunkFrames(dataset, HORIZON).batch([0, 1])
    with pytest.raises(ValueError, match="observation.images.front"):
        policy.predict_action_chunk({k: v for k, v in batch.items() if k != "observation.images.front"})
    with pytest.raises(ValueError, match="observation.state"):
        policy.predict_action_chunk({**batch, "observation.state": torch.zeros(2, 3)})
    with pytest.raises(ValueError, match="task"):
        policy.predict_action_chunk({**batch, "task": "one string"})
    with pytest.raises(ValueError, match="action"):
        policy({**batch, "action": torch.zeros(2, 3, 2)})


def test_rgb_policy_trains_and_encodes_observation_once_per_chunk() -> None:
    dataset = make_dataset({"front": (16, 16), "wrist": (12, 12)})
    policy = make_policy(dataset)
    frames = ActionChunkFrames(dataset, HORIZON)
    result = Trainer(policy, frames, TrainConfig(steps=30, batch_size=16, lr=1e-3, warmup_steps=5)).run(
        progress=False
    )
    assert np.isfinite(result.losses).all()
    calls: dict[str, int] = {}
    for name, layer in placed(policy, "projections_adaln").items():
        layer.register_forward_hook(lambda *_, n=name: calls.__setitem__(n, calls.get(n, 0) + 1))
    policy.predict_action_chunk(frames.batch([0, 1, 2]), seed=0, num_inference_steps=5)
    projections = ["proj_images.front", "proj_images.wrist", "proj_text", "proj_state", "proj_cond"]
    assert {n: calls[n] for n in projections} == dict.fromkeys(projections, 1)
    # every step's conditioning is known up front: each AdaLN module runs once, on all 5 steps
    assert {n: c for n, c in calls.items() if n not in projections} == {
        "decoder.blocks.0.adaln": 1,
        "decoder.blocks.1.adaln": 1,
    }
    assert policy.step_batched_layers() == ["decoder.blocks.0.adaln", "decoder.blocks.1.adaln"]


def euler_step_by_step(policy: FlowMatchingPolicy, batch: dict, seed: int, steps: int) -> torch.Tensor:
    """The Euler loop written out, one ``velocity`` call (AdaLN included) per integration step."""
    generator = torch.Generator().manual_seed(seed)
    size = batch["observation.state"].shape[0]
    x = torch.randn((size, HORIZON, policy.config.schema.action_dim), generator=generator)
    with torch.no_grad():
        obs = policy.encode_observation(batch)
        for k in range(steps):
            x = x + (1.0 / steps) * policy.velocity(x, torch.full((size,), k / steps), obs)
    return policy.normalizer.unaction(x)


def test_chunk_with_modulations_of_all_steps_at_once_equals_the_step_by_step_loop(trained) -> None:
    policy, frames, _ = trained
    batch = frames.batch([0, 5, 17, 30])
    chunk = policy.predict_action_chunk(batch, seed=3, num_inference_steps=7)
    torch.testing.assert_close(chunk, euler_step_by_step(policy, batch, 3, 7), rtol=1e-5, atol=1e-5)
    assert not torch.allclose(chunk, euler_step_by_step(policy, batch, 3, 6), atol=1e-3)


class Doubling(torch.nn.Module):
    """A stand-in for a CLARE adapter wrapper: the frozen layer plus a side branch."""

    def __init__(self, layer: torch.nn.Linear) -> None:
        super().__init__()
        self.layer = layer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return 2 * self.layer(x)


def placed(policy: FlowMatchingPolicy, kind: str = "cond") -> dict[str, torch.nn.Module]:
    return target_layers(policy, ClareConfig(layer_kind=kind))


def old_placement(policy: FlowMatchingPolicy, kind: str) -> list[str]:
    """The table FlowMatchingPolicy.expandable_layers held before placements moved to ClareConfig:
    the modules every stored layer_kind must still name, in this order."""
    features = [f"proj_images.{cam}" for cam in policy.cameras]
    features += ["proj_text"] if policy.text_encoder is not None else []
    features.append("proj_state")
    projections = [*features, "proj_cond"]
    adaln = [f"decoder.blocks.{i}.adaln" for i in range(policy.config.num_layers)]
    decoder = [
        f"decoder.blocks.{i}.ffn.{fc}" for i in range(policy.config.num_layers) for fc in ("fc1", "fc2")
    ]
    encoder = [
        f"encoder.layers.{i}.ffn.{fc}"
        for i in range(policy.config.num_encoder_layers)
        for fc in ("fc1", "fc2")
    ]
    kinds = {
        "cond": ["proj_cond"],
        "features": features,
        "projections": projections,
        "projections_adaln": projections + adaln,
        "default": projections + adaln,
        "instructed_adaln": [m for m in projections if m in ("proj_text", "proj_cond")] + adaln,
        "adaln": adaln,
        "decoder": decoder,
    }
    if policy.config.architecture == "dit_encdec":
        kinds |= {"encoder": encoder, "encoder_decoder": encoder + decoder}
    return kinds.get(kind, [])


@pytest.mark.parametrize("architecture", ["dit_dec", "dit_encdec"])
@pytest.mark.parametrize("cameras", [None, {"front": (16, 16), "wrist": (12, 12)}])
@pytest.mark.parametrize("text", ["hashed", "none"])
def test_every_placement_names_the_modules_it_always_named(architecture: str, cameras, text: str) -> None:
    dataset = make_dataset(cameras, episodes=1, length=5)
    policy = make_policy(dataset, architecture=architecture, text_encoder=text)
    for kind in PLACEMENTS:
        expected = old_placement(policy, kind)
        if expected:
            assert list(placed(policy, kind)) == expected, kind
        else:
            with pytest.raises(ValueError, match=kind):
                placed(policy, kind)


def test_target_modules_are_checked_against_the_model(trained) -> None:
    policy, _, _ = trained
    assert list(
        target_layers(policy, ClareConfig(target_modules=("proj_state", r"decoder\.blocks\.1\..*fc2")))
    ) == [
        "proj_state",
        "decoder.blocks.1.ffn.fc2",
    ]
    with pytest.raises(ValueError, match="proj_stat"):  # a typo fails, rather than shrink the model
        target_layers(policy, ClareConfig(target_modules=("proj_state", "proj_stat")))
    with pytest.raises(ValueError, match="Linear"):
        target_layers(policy, ClareConfig(target_modules=("decoder",)))
    with pytest.raises(ValueError, match="layer_kind"):
        ClareConfig(layer_kind="projection")
    with pytest.raises(ValueError, match="regular expression"):
        ClareConfig(target_modules=("proj_(",))


def test_expandable_layers_are_ordered_paths_that_accept_wrappers(trained) -> None:
    policy, frames, _ = trained
    layers = placed(policy, "projections_adaln")
    assert list(layers) == [
        "proj_text",
        "proj_state",
        "proj_cond",
        "decoder.blocks.0.adaln",
        "decoder.blocks.1.adaln",
    ]
    assert all(isinstance(layer, torch.nn.Linear) for layer in layers.values())
    batch = frames.batch([0, 1])
    before = policy.predict_action_chunk(batch, seed=1)
    copy = make_policy(make_dataset())
    copy.load_state_dict(policy.state_dict())
    copy.set_submodule("proj_state", Doubling(copy.get_submodule("proj_state")))
    assert not torch.equal(before, copy.predict_action_chunk(batch, seed=1))
    copy.set_submodule("proj_state", copy.get_submodule("proj_state").layer)
    assert torch.equal(before, copy.predict_action_chunk(batch, seed=1))


def test_dit_encdec_trains_and_exposes_encoder_layers() -> None:
    torch.manual_seed(0)
    dataset = make_dataset()
    policy = make_policy(dataset, architecture="dit_encdec")
    assert policy.config.num_encoder_layers == 2
    frames = ActionChunkFrames(dataset, HORIZON)
    result = Trainer(policy, frames, TrainConfig(steps=300, batch_size=32, lr=1e-3, warmup_steps=20)).run(
        progress=False
    )
    assert np.mean(result.losses[-20:]) < 0.3 * np.mean(result.losses[:20])
    assert masked_error(policy, frames) < 0.25
    assert list(placed(policy, "encoder")) == [
        f"encoder.layers.{i}.ffn.{fc}" for i in range(2) for fc in ("fc1", "fc2")
    ]
    both = placed(policy, "encoder_decoder")
    assert list(both)[:4] == list(placed(policy, "encoder")) and len(both) == 8


def test_presets_and_config_validation() -> None:
    schema = FeatureSchema(39, 4, {"corner": (64, 64)})
    sizes = {name: PolicyConfig.preset(name, schema).dim for name in ("tiny", "small", "paper")}
    assert sizes["tiny"] < sizes["small"] < sizes["paper"] == 512
    paper = PolicyConfig.preset("paper", schema)
    assert (paper.num_layers, paper.num_heads, paper.chunk_size, paper.n_action_steps) == (6, 16, 16, 8)
    assert paper.num_inference_steps == 10
    assert PolicyConfig.from_dict(paper.to_dict()) == paper
    with pytest.raises(ValueError, match="unknown policy preset 'huge'"):
        PolicyConfig.preset("huge", schema)
    with pytest.raises(ValueError, match="multiple of num_heads"):
        PolicyConfig.preset("tiny", schema, dim=100, num_heads=3)
    with pytest.raises(ValueError, match="vision_backbone_path"):
        PolicyConfig.preset("tiny", schema, vision_encoder="pretrained")
    with pytest.raises(ValueError, match="unknown PolicyConfig fields"):
        PolicyConfig.from_dict({**paper.to_dict(), "bogus": 1})


def test_normalisation_statistics_come_from_the_data_and_are_applied() -> None:
    dataset = make_dataset()
    for episode in dataset.episodes:
        episode.action[:, 1] = 5.0  # a constant dimension: left unscaled, not divided by ~0
        episode.state[:, 0] = -2.0
    stats = NormalizationStats.from_dataset(dataset)
    actions = np.concatenate([e.action for e in dataset.episodes])
    assert np.allclose(stats.action_mean, actions.mean(0), atol=1e-5)
    assert stats.action_std[1] == 1.0 and stats.state_std[0] == 1.0
    assert stats.action_std[0] != 1.0 and (stats.state_std[1:] != 1.0).all()
    # a later task that moves the constant dimension sees it in its own units, not scaled up
    moved = torch.full((1, dataset.schema.state_dim), 0.0)
    moved[0, 0] = -1.0
    assert torch.isclose(make_policy(dataset).normalizer.state(moved)[0, 0], torch.tensor(1.0))
    policy = make_policy(dataset)
    normalised = policy.normalizer.action(torch.from_numpy(actions))
    assert torch.isfinite(normalised).all() and torch.allclose(normalised[:, 1], torch.zeros(len(actions)))
    assert torch.allclose(policy.normalizer.unaction(normalised), torch.from_numpy(actions), atol=1e-5)
    assert NormalizationStats.from_dict(stats.to_dict()).to_dict() == stats.to_dict()
    with pytest.raises(ValueError, match="action_std"):
        NormalizationStats.from_dict({k: v for k, v in stats.to_dict().items() if k != "action_std"})


def test_a_checkpoint_that_stored_a_constant_std_as_zero_loads_it_unscaled() -> None:
    stored = NormalizationStats.identity(3, 2).to_dict()
    stored["state_std"] = [0.2, 0.0, 0.0004]  # written before constants were left unscaled
    loaded = NormalizationStats.from_dict(stored)
    assert loaded.state_std.tolist() == pytest.approx([0.2, 1.0, 1.0])


def test_the_shipped_base_scales_no_state_dimension_up_more_than_its_own_spread() -> None:
    """Issue 25: the shipped asset stored std 0 for the second-object slots (dims 11-17 and 29-35), and
    the std floor of 1e-3 multiplied a later task's nail position by 1000. Loaded now, a step of 1.0
    moves a dimension that never varied in pre-training by exactly 1.0, and any other by 1/std, at most
    10: the asset was re-saved with ``floor_state_std`` (the hand's x had a pre-training std of 8.4 cm,
    11.9 per unit)."""
    policy = FlowMatchingPolicy.from_pretrained(REPO_ROOT / "assets" / "base-tiny-state")
    dim = policy.config.schema.state_dim
    origin = torch.zeros(1, dim)
    steps = policy.normalizer.state(origin + torch.eye(dim)) - policy.normalizer.state(origin)
    moved = steps.diagonal()
    assert float(moved.max()) <= 10.0 * (1 + 1e-5)  # float32 rounding of (x - mean) / std
    constant = [*range(11, 18), *range(29, 36)]
    assert torch.allclose(moved[constant], torch.ones(len(constant)))


def test_new_statistics_floor_a_narrow_state_dimension_and_leave_actions_alone() -> None:
    dataset = make_dataset()
    rng = np.random.default_rng(0)
    for episode in dataset.episodes:
        episode.state[:, 1] = 0.3 + 0.01 * rng.standard_normal(len(episode.state))  # a 1 cm spread
        episode.action[:, 0] = 0.01 * rng.standard_normal(len(episode.action))
    stats = NormalizationStats.from_dataset(dataset)
    assert stats.state_std[1] == pytest.approx(0.1)
    assert stats.action_std[0] < 0.02  # the flow's target keeps its own spread


def test_flooring_a_base_state_std_keeps_its_actions() -> None:
    """``floor_state_std`` moves the narrow dimensions' scale into ``proj_state``'s columns: the same
    actions for the same raw states, and no normalised step above 10 per unit."""
    dataset = make_dataset()
    policy = make_policy(dataset).eval()
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():  # away from the initialisation, whose zeroed output ignores the state
        for parameter in policy.parameters():
            parameter.add_(0.05 * torch.randn(parameter.shape, generator=generator))
    narrow = np.array(policy.normalizer.stats.state_std)
    narrow[:2] = [0.02, 0.05]
    policy.normalizer.stats.state_std = narrow
    policy.normalizer.state_std.copy_(torch.as_tensor(narrow))
    dim = dataset.schema.state_dim
    batch = {STATE: np.random.default_rng(1).standard_normal((4, dim)).astype(np.float32), TASK: ["t"] * 4}
    with torch.inference_mode():
        before = policy.predict_action_chunk(batch, seed=3)
        assert policy.floor_state_std() == 2
        after = policy.predict_action_chunk(batch, seed=3)
    assert torch.allclose(before, after, atol=1e-5)
    steps = policy.normalizer.state(torch.eye(dim)) - policy.normalizer.state(torch.zeros(1, dim))
    assert float(steps.diagonal().max()) <= 10.0 * (1 + 1e-5)
    assert policy.manifest()["normalization"]["state_std"][:2] == pytest.approx([0.1, 0.1])
