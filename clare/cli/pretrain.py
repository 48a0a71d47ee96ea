"""``clare pretrain``: train the base policy (stage 0) on demonstration datasets, resumably.

Heavy imports (torch, the readers) happen inside the command so ``clare --help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    from clare.data import EpisodeDataset, FeatureSchema
    from clare.policy import PolicyConfig


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=1)


def pretrain(
    data: list[Path] = typer.Option(..., "--data", help="dataset directory or file; repeat to concatenate"),
    out: Path = typer.Option(..., help="run directory: the finished policy and its checkpoints"),
    config: str = typer.Option("small", help="policy preset: tiny, small or paper"),
    obs: str = typer.Option("state", help="observation mode: state (cameras ignored, never decoded) or rgb"),
    state_key: list[str] = typer.Option(
        [],
        "--state-key",
        help="an observation.* key of the state vector; repeat for several, in order "
        "(default: observation.state alone)",
    ),
    steps: int = typer.Option(
        3000, min=1, help="total optimisation steps (a resumed run counts the done ones)"
    ),
    batch_size: int = typer.Option(64, min=1, help="action chunks per optimisation step"),
    lr: float = typer.Option(
        3e-4,
        min=0.0,
        help="peak AdamW learning rate: linear warm-up over the first 100 steps, then cosine decay to 10%",
    ),
    seed: int = typer.Option(
        0,
        min=0,
        help="seed of the frames each batch draws and of the flow-matching noise (the network's "
        "initialisation is not seeded)",
    ),
    checkpoint_every: int = typer.Option(500, min=1, help="steps between resumable checkpoints"),
    architecture: str = typer.Option("dit_dec", help="dit_dec, or dit_encdec for the ablation"),
    text_encoder: str = typer.Option("auto", help="auto, minilm, hashed or none"),
    vision_backbone: Path | None = typer.Option(
        None, help="rgb: local directory of a pretrained vision model (transformers) instead of the CNN"
    ),
    threads: int | None = typer.Option(
        None, min=1, help="torch CPU threads (1 is fastest on a machine shared with other jobs)"
    ),
) -> None:
    """Pre-train the base flow-matching policy; rerun the same command to resume from its last checkpoint."""
    import torch

    from clare.data import DatasetError
    from clare.data.frames import ActionChunkFrames
    from clare.policy import FlowMatchingPolicy, NormalizationStats, PolicyConfig
    from clare.policy.configuration import CONFIG_NAME
    from clare.policy.datasets import concatenate, select_observations
    from clare.policy.training import TrainConfig, Trainer, last_checkpoint

    if obs not in ("state", "rgb"):
        _fail(f"--obs must be state or rgb, got {obs!r}")
    if threads is not None:
        torch.set_num_threads(threads)
    if last_checkpoint(out) is None and (out / CONFIG_NAME).exists():
        _fail(f"{out} already holds a policy and no checkpoint to resume; choose a new --out")
    try:
        train = TrainConfig(
            steps=steps, batch_size=batch_size, lr=lr, seed=seed, checkpoint_every=checkpoint_every
        )
        dataset = select_observations(concatenate(_load_all(data, state_key, obs)), obs)
        checkpoint = last_checkpoint(out)
        if checkpoint is not None:
            trainer = Trainer.resume(out, ActionChunkFrames(dataset, _chunk_size(checkpoint)), train)
            _check_same_run(trainer.policy.config, config, architecture, dataset.schema)
            typer.echo(f"resuming {out} from step {trainer.step}")
        else:
            overrides = {"architecture": architecture, "text_encoder": text_encoder}
            if vision_backbone is not None:
                overrides.update(
                    vision_encoder="pretrained", vision_backbone_path=str(vision_backbone.resolve())
                )
            policy_config = PolicyConfig.preset(config, dataset.schema, **overrides)
            policy = FlowMatchingPolicy(policy_config, NormalizationStats.from_dataset(dataset))
            frames = ActionChunkFrames(dataset, policy_config.chunk_size)
            trainer = Trainer(policy, frames, train, out)
            typer.echo(
                f"pretraining a {config} {architecture} policy ({policy.num_parameters():,} parameters) on "
                f"{dataset.num_frames} frames of {len(dataset.episodes)} episodes; "
                f"tasks: {', '.join(dataset.tasks)}"
            )
    except (DatasetError, ValueError, FileNotFoundError, ImportError) as error:
        _fail(str(error))
    result = trainer.run(progress=True)
    if result.steps > result.start_step:
        trainer.save_checkpoint()
    path = trainer.finish()
    typer.echo(
        f"done: {result.steps} steps, final loss {result.final_loss:.4f}, "
        f"{result.samples_per_second:.0f} samples/s; policy saved to {path}"
    )


def _load_all(paths: list[Path], state_keys: list[str], obs: str) -> list[EpisodeDataset]:
    """Each dataset with the state built from ``state_keys``; ``--obs state`` decodes no camera."""
    from clare.data import load_dataset

    cameras = () if obs == "state" else None
    datasets = []
    for path in paths:
        dataset = load_dataset(path, state_keys=state_keys or None, cameras=cameras, progress=True)
        for name, reason in dataset.ignored.items():
            typer.echo(f"{path.name}: ignoring {name} ({reason})")
        datasets.append(dataset)
    return datasets


def _chunk_size(checkpoint: Path) -> int:
    import json

    from clare.policy.configuration import CONFIG_NAME

    return int(json.loads((checkpoint / CONFIG_NAME).read_text())["config"]["chunk_size"])


def _check_same_run(saved: PolicyConfig, preset: str, architecture: str, schema: FeatureSchema) -> None:
    if saved.preset_name != preset or saved.architecture != architecture:
        raise ValueError(
            f"the checkpoint in this run directory is a {saved.preset_name} {saved.architecture} policy; "
            f"rerun with --config {saved.preset_name} --architecture {saved.architecture} or use a new --out"
        )
    if saved.schema != schema:
        raise ValueError(f"the datasets' schema {schema} differs from the checkpoint's {saved.schema}")
