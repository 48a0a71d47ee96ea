"""Pre-training: frozen encoders stay frozen, checkpoints resume exactly, and the ``clare pretrain`` CLI."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from clare.data.frames import ActionChunkFrames
from clare.data.lerobot import write_lerobot
from clare.policy import FlowMatchingPolicy
from clare.policy.training import TrainConfig, Trainer, last_checkpoint
from clare_cli import app
from tests.lerobot_video import video_dataset
from tests.test_data_video import add_state_key
from tests.test_policy import HORIZON, make_dataset, make_policy

runner = CliRunner()


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread() -> Iterator[None]:
    """These models are tiny: one thread is as fast, and far faster on a CPU shared with other jobs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {name: p.detach().clone() for name, p in module.named_parameters()}


def test_frozen_encoders_get_no_gradient_and_do_not_change() -> None:
    dataset = make_dataset({"front": (16, 16)})
    policy = make_policy(dataset)
    frames = ActionChunkFrames(dataset, HORIZON)
    batch = frames.batch(np.arange(12))
    text_before = policy.text_encoder.encode(batch["task"]).clone()
    # Stage 0 trains the CNN ...
    cnn_before = snapshot(policy.vision_encoder)
    Trainer(policy, frames, TrainConfig(steps=5, batch_size=8, warmup_steps=1)).run(progress=False)
    assert any(not torch.equal(cnn_before[n], p) for n, p in policy.vision_encoder.named_parameters())
    # ... and after it the CNN is frozen: no gradient, no change, while the projections still learn.
    policy.freeze_vision_encoder()
    assert policy.config.vision_frozen
    vision, projection = snapshot(policy.vision_encoder), snapshot(policy.proj_images)
    loss, _ = policy(batch)
    loss.backward()
    assert all(p.grad is None for p in policy.vision_encoder.parameters())
    policy.zero_grad(set_to_none=True)
    Trainer(policy, frames, TrainConfig(steps=5, batch_size=8, warmup_steps=1)).run(progress=False)
    assert all(torch.equal(vision[n], p) for n, p in policy.vision_encoder.named_parameters())
    assert any(not torch.equal(projection[n], p) for n, p in policy.proj_images.named_parameters())
    assert torch.equal(policy.text_encoder.encode(batch["task"]), text_before)
    assert not any(isinstance(v, torch.nn.Parameter) for v in vars(policy.text_encoder).values())


def test_interrupted_training_resumes_to_the_same_weights(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    dataset = make_dataset()
    frames = ActionChunkFrames(dataset, HORIZON)
    config = TrainConfig(steps=10, batch_size=8, warmup_steps=2, checkpoint_every=4)
    torch.manual_seed(1)
    straight = Trainer(make_policy(dataset), frames, config)
    straight.run(progress=False)

    torch.manual_seed(1)
    interrupted = Trainer(make_policy(dataset), frames, config, tmp_path)
    original_step = Trainer.train_step

    def crash_after_six(self: Trainer) -> float:
        if self.step == 6:
            raise KeyboardInterrupt
        return original_step(self)

    monkeypatch.setattr(Trainer, "train_step", crash_after_six)
    with pytest.raises(KeyboardInterrupt):
        interrupted.run(progress=False)
    monkeypatch.setattr(Trainer, "train_step", original_step)
    assert last_checkpoint(tmp_path) == tmp_path / "checkpoints" / "last"

    resumed = Trainer.resume(tmp_path, frames, config)
    assert resumed.step == 4
    result = resumed.run(progress=False)
    assert (result.start_step, result.steps, len(result.losses)) == (4, 10, 6)
    for name, value in straight.policy.state_dict().items():
        assert torch.equal(value, resumed.policy.state_dict()[name]), name


def test_trainer_rejects_mismatched_frames() -> None:
    dataset = make_dataset()
    with pytest.raises(ValueError, match="horizon 4"):
        Trainer(make_policy(dataset), ActionChunkFrames(dataset, 4), TrainConfig(steps=1))
    with pytest.raises(ValueError, match="steps"):
        TrainConfig(steps=0)


@pytest.fixture
def dataset_dirs(tmp_path: Path) -> list[Path]:
    full = make_dataset({"front": (16, 16)}, episodes=4, length=20)
    halves = [
        type(full)(full.schema, full.episodes[:2], full.fps),
        type(full)(full.schema, full.episodes[2:], full.fps),
    ]
    return [write_lerobot(half, tmp_path / f"data{i}") for i, half in enumerate(halves)]


def pretrain_args(dirs: list[Path], out: Path, *extra: str) -> list[str]:
    args = [
        "pretrain",
        "--config",
        "tiny",
        "--out",
        str(out),
        "--batch-size",
        "8",
        "--text-encoder",
        "hashed",
    ]
    for directory in dirs:
        args += ["--data", str(directory)]
    return args + list(extra)


def test_pretrain_cli_trains_saves_and_resumes(dataset_dirs: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = runner.invoke(app, pretrain_args(dataset_dirs, out, "--steps", "4", "--checkpoint-every", "3"))
    assert result.exit_code == 0, result.output
    assert "80 frames of 4 episodes" in result.output
    policy = FlowMatchingPolicy.from_pretrained(out)
    assert policy.config.schema.cameras == {} and policy.config.vision_frozen
    assert policy.config.preset_name == "tiny"

    result = runner.invoke(app, pretrain_args(dataset_dirs, out, "--steps", "6", "--checkpoint-every", "3"))
    assert result.exit_code == 0, result.output
    assert "resuming" in result.output and "from step 4" in result.output
    assert "done: 6 steps" in result.output
    assert torch.load(out / "checkpoints" / "last" / "training_state.pt", weights_only=False)["step"] == 6

    result = runner.invoke(
        app, pretrain_args(dataset_dirs, out, "--steps", "6", "--architecture", "dit_encdec")
    )
    assert result.exit_code == 1
    assert "--architecture dit_dec" in result.output


def test_pretrain_cli_rgb_and_bad_input(dataset_dirs: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "rgb"
    result = runner.invoke(app, pretrain_args(dataset_dirs[:1], out, "--obs", "rgb", "--steps", "2"))
    assert result.exit_code == 0, result.output
    assert FlowMatchingPolicy.from_pretrained(out).config.schema.cameras == {"front": (16, 16)}

    state_only = write_lerobot(make_dataset(episodes=2, length=20), tmp_path / "state")
    result = runner.invoke(app, pretrain_args([state_only], tmp_path / "x", "--obs", "rgb", "--steps", "1"))
    assert result.exit_code == 1 and "needs a dataset with camera images" in result.output
    result = runner.invoke(app, pretrain_args([state_only, dataset_dirs[0]], tmp_path / "y", "--steps", "1"))
    assert result.exit_code == 0, result.output  # --obs state: the second one's camera is ignored
    assert "ignoring observation.images.front" in result.output
    result = runner.invoke(
        app, pretrain_args([state_only, two_key_dir(tmp_path)], tmp_path / "w", "--steps", "1")
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(
        app,
        pretrain_args(
            [state_only, two_key_dir(tmp_path)],
            tmp_path / "v",
            "--steps",
            "1",
            "--state-key",
            "observation.state",
            "--state-key",
            "observation.environment_state",
        ),
    )
    assert result.exit_code == 1 and "observation.environment_state" in result.output
    result = runner.invoke(app, pretrain_args([tmp_path / "missing"], tmp_path / "z", "--steps", "1"))
    assert result.exit_code == 1 and "does not exist" in result.output
    FlowMatchingPolicy.from_pretrained(out).save_pretrained(tmp_path / "finished")
    result = runner.invoke(app, pretrain_args(dataset_dirs[:1], tmp_path / "finished", "--steps", "1"))
    assert result.exit_code == 1 and "already holds a policy" in result.output
    assert not (tmp_path / "x").exists() and not (tmp_path / "z").exists()


def two_key_dir(tmp_path: Path) -> Path:
    """A LeRobot dataset whose state is split over observation.state and observation.environment_state,
    with its camera stored as AV1 video."""
    root = tmp_path / "two-keys"
    if not root.exists():
        video_dataset(make_dataset({"front": (32, 32)}, episodes=2, length=20), root)
        add_state_key(
            root, "observation.environment_state", np.linspace(0, 1, 80, dtype=np.float32).reshape(40, 2)
        )
    return root


def test_pretrain_cli_trains_a_state_split_over_keys_beside_a_video_camera(tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = [
        "--steps",
        "3",
        "--state-key",
        "observation.state",
        "--state-key",
        "observation.environment_state",
    ]
    result = runner.invoke(app, pretrain_args([two_key_dir(tmp_path)], out, *args))
    assert result.exit_code == 0, result.output
    assert "ignoring observation.images.front" in result.output
    schema = FlowMatchingPolicy.from_pretrained(out).config.schema
    assert schema.state_keys == (("observation.state", 4), ("observation.environment_state", 2))

    result = runner.invoke(
        app, pretrain_args([two_key_dir(tmp_path)], tmp_path / "rgb", "--obs", "rgb", *args)
    )
    assert result.exit_code == 0, result.output
    assert FlowMatchingPolicy.from_pretrained(tmp_path / "rgb").config.schema.cameras == {"front": (32, 32)}
