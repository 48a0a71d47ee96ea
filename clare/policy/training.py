"""Pre-training (stage 0): AdamW with warm-up and cosine decay, periodic resumable checkpoints.

A run directory holds the finished policy (``model.safetensors`` + ``config.json``) and, while it
trains, ``checkpoints/last`` with the policy plus optimizer, schedule and random-number state, so an
interrupted run continues where it stopped and draws the same batches it would have drawn.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from clare.data.frames import ActionChunkFrames
from clare.policy.modeling import FlowMatchingPolicy
from clare.progress import progress_bar

CHECKPOINT_DIR = "checkpoints"
LAST = "last"
TRAINING_STATE = "training_state.pt"
TRAINING_CONFIG = "training.json"
LOSS_CURVE = "loss_curve.json"
CURVE_EVERY = 50  # steps per point of the loss curve (each point is the mean loss of those steps)


@dataclass
class TrainConfig:
    steps: int = 3000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    grad_clip: float = 1.0
    checkpoint_every: int = 500
    seed: int = 0

    def __post_init__(self) -> None:
        if self.steps <= 0 or self.batch_size <= 0:
            raise ValueError(f"steps ({self.steps}) and batch_size ({self.batch_size}) must be positive")
        if self.lr <= 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if self.checkpoint_every <= 0:
            raise ValueError(f"checkpoint_every must be positive, got {self.checkpoint_every}")


@dataclass
class TrainResult:
    start_step: int
    steps: int
    final_loss: float
    samples_per_second: float
    losses: list[float] = field(default_factory=list)


def lr_factor(step: int, config: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to 10% of the peak rate."""
    if step < config.warmup_steps:
        return (step + 1) / config.warmup_steps
    span = max(1, config.steps - config.warmup_steps)
    progress = min(1.0, (step - config.warmup_steps) / span)
    return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * progress))


def last_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint (``.old`` covers a crash in the middle of a swap)."""
    root = Path(run_dir) / CHECKPOINT_DIR
    for path in (root / LAST, root / ".old"):
        if (path / TRAINING_STATE).is_file():
            return path
    return None


class Trainer:
    """Trains one policy on one set of frames; ``run`` may be called on a resumed trainer."""

    def __init__(
        self,
        policy: FlowMatchingPolicy,
        frames: ActionChunkFrames,
        config: TrainConfig,
        run_dir: str | Path | None = None,
    ) -> None:
        if frames.horizon != policy.config.chunk_size:
            raise ValueError(
                f"frames have horizon {frames.horizon}, "
                f"the policy predicts chunks of {policy.config.chunk_size}"
            )
        if len(frames) == 0:
            raise ValueError("no training frames")
        self.policy = policy
        self.frames = frames
        self.config = config
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.step = 0
        self.curve: list[tuple[int, float]] = []  # (step, mean flow loss of the CURVE_EVERY steps up to it)
        self._window: list[float] = []
        self.rng = np.random.default_rng(config.seed)
        self.generator = torch.Generator(device="cpu").manual_seed(config.seed)
        params = [p for p in policy.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda s: lr_factor(s, config))

    @classmethod
    def resume(
        cls,
        run_dir: str | Path,
        frames: ActionChunkFrames,
        config: TrainConfig,
        device: str | torch.device = "cpu",
    ) -> Trainer:
        """Continue from ``run_dir/checkpoints/last`` on ``device``; the policy comes from that checkpoint."""
        checkpoint = last_checkpoint(run_dir)
        if checkpoint is None:
            raise FileNotFoundError(f"no checkpoint to resume in {run_dir}")
        policy = FlowMatchingPolicy.from_pretrained(checkpoint).to(device)
        trainer = cls(policy, frames, config, run_dir)
        # The optimizer's state follows its parameters' device when loaded, wherever it was saved.
        state = torch.load(checkpoint / TRAINING_STATE, map_location="cpu", weights_only=False)
        trainer.optimizer.load_state_dict(state["optimizer"])
        trainer.scheduler.load_state_dict(state["scheduler"])
        trainer.step = int(state["step"])
        trainer.rng.bit_generator.state = state["numpy_rng"]
        trainer.generator.set_state(state["torch_rng"])
        trainer.curve = [(int(step), float(loss)) for step, loss in state.get("curve", [])]
        trainer._window = [float(loss) for loss in state.get("window", [])]
        return trainer

    def train_step(self) -> float:
        indices = self.rng.integers(0, len(self.frames), size=self.config.batch_size)
        loss, info = self.policy(self.frames.batch(indices), generator=self.generator)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.optimizer.param_groups[0]["params"], self.config.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        self._window.append(info["loss"])
        if self.step % CURVE_EVERY == 0:
            self.curve.append((self.step, float(np.mean(self._window))))
            self._window = []
        return info["loss"]

    def run(self, progress: bool = True, description: str = "pretrain") -> TrainResult:
        """Train up to ``config.steps`` in total, checkpointing every ``checkpoint_every`` steps."""
        start = self.step
        self.policy.train()
        losses: list[float] = []
        began = time.perf_counter()
        with progress_bar(
            total=self.config.steps, initial=start, desc=description, disable=not progress
        ) as bar:
            while self.step < self.config.steps:
                losses.append(self.train_step())
                bar.update(1)
                if self.step % 10 == 0:
                    bar.set_postfix(
                        loss=f"{np.mean(losses[-10:]):.4f}", lr=f"{self.scheduler.get_last_lr()[0]:.2e}"
                    )
                if self.run_dir is not None and self.step % self.config.checkpoint_every == 0:
                    self.save_checkpoint()
        elapsed = time.perf_counter() - began
        self.policy.eval()
        done = self.step - start
        return TrainResult(
            start_step=start,
            steps=self.step,
            final_loss=float(np.mean(losses[-20:])) if losses else float("nan"),
            samples_per_second=done * self.config.batch_size / elapsed if done and elapsed > 0 else 0.0,
            losses=losses,
        )

    def save_checkpoint(self) -> Path:
        """Write the checkpoint beside the old one, then swap, so a crash never leaves a torn one."""
        if self.run_dir is None:
            raise ValueError("this trainer has no run directory to checkpoint into")
        root = self.run_dir / CHECKPOINT_DIR
        root.mkdir(parents=True, exist_ok=True)
        staging = root / f".step-{self.step}"
        shutil.rmtree(staging, ignore_errors=True)
        self.policy.save_pretrained(staging)
        state: dict[str, Any] = {
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step,
            "numpy_rng": self.rng.bit_generator.state,
            "torch_rng": self.generator.get_state(),
            "curve": self.curve,
            "window": self._window,
        }
        torch.save(state, staging / TRAINING_STATE)
        (staging / TRAINING_CONFIG).write_text(json.dumps(asdict(self.config), indent=2))
        last = root / LAST
        old = root / ".old"
        shutil.rmtree(old, ignore_errors=True)
        if last.exists():
            last.rename(old)
        staging.rename(last)
        shutil.rmtree(old, ignore_errors=True)
        self.write_curve()
        return last

    def write_curve(self) -> Path:
        """``loss_curve.json`` in the run directory: the batch size and (step, mean loss) points so far."""
        if self.run_dir is None:
            raise ValueError("this trainer has no run directory to write into")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        path = self.run_dir / LOSS_CURVE
        data = {"every": CURVE_EVERY, "batch_size": self.config.batch_size, "points": self.curve}
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(data))
        tmp.replace(path)
        return path

    def finish(self) -> Path:
        """Freeze the vision encoder (end of stage 0) and write the finished policy into the run directory."""
        if self.run_dir is None:
            raise ValueError("this trainer has no run directory to save into")
        self.policy.freeze_vision_encoder()
        self.write_curve()
        return self.policy.save_pretrained(self.run_dir)
