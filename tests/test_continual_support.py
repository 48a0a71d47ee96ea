"""Builders shared by the clare.continual tests: a tiny state-only policy, synthetic tasks, fake stages."""

from __future__ import annotations

import numpy as np
import torch

from clare.continual import ClareConfig, ClarePolicy, LayerDecisionPlan
from clare.data import Episode, EpisodeDataset, FeatureSchema
from clare.data.frames import ActionChunkFrames
from clare.policy import FlowMatchingPolicy, PolicyConfig

SCHEMA = FeatureSchema(state_dim=4, action_dim=2)
HORIZON = 8


def tiny_base(seed: int = 0, text_encoder: str = "none") -> FlowMatchingPolicy:
    torch.manual_seed(seed)
    config = PolicyConfig.preset(
        "tiny",
        SCHEMA,
        dim=32,
        num_layers=2,
        num_heads=2,
        text_encoder=text_encoder,
        chunk_size=HORIZON,
        n_action_steps=4,
        num_inference_steps=5,
    )
    return FlowMatchingPolicy(config).eval()


def task_dataset(task: int, episodes: int = 8, length: int = 20, seed: int = 0) -> EpisodeDataset:
    """Task k: states near a corner of its own (far from the others), a task-specific action law."""
    rng = np.random.default_rng([task, seed])
    center = np.zeros(SCHEMA.state_dim, np.float32)
    center[task % SCHEMA.state_dim] = 4.0 if task < SCHEMA.state_dim else -4.0
    result = []
    for _ in range(episodes):
        state = (center + rng.normal(0.0, 0.3, (length, SCHEMA.state_dim))).astype(np.float32)
        action = np.stack([np.sin(state[:, 0] + task), np.cos(state[:, 1] * (task + 1))], 1).astype(
            np.float32
        )
        result.append(Episode(task=f"task {task}", state=state, action=action))
    return EpisodeDataset(SCHEMA, result)


def held_out_batch(task: int, frames: int = 24) -> dict:
    """Frames of task ``task`` from episodes the stage never saw."""
    data = ActionChunkFrames(task_dataset(task, episodes=2, seed=1000 + task), HORIZON)
    return data.batch(np.linspace(0, len(data) - 1, frames).astype(int))


def synthesize_stage(model: ClarePolicy, expand: dict[str, bool], generator: torch.Generator) -> None:
    """Grow one stage without training: random adapter and discriminator weights, random statistics."""
    stage = model.num_stages + 1
    plans = {}
    for layer in model.expandable():
        if expand.get(layer.name, False) or not layer.adapters:
            plans[layer.name] = LayerDecisionPlan(True, len(layer.adapters), "synthetic")
        else:
            link = int(torch.randint(len(layer.adapters), (1,), generator=generator))
            plans[layer.name] = LayerDecisionPlan(False, link, "synthetic")
    model.grow(stage, plans)
    with torch.no_grad():
        for layer in model.expandable():
            for module in layer.stage_modules(stage).values():
                for p in module.parameters():
                    p.copy_(torch.randn(p.shape, generator=generator) * 0.3)
            discriminator = layer.discriminator_of(stage)
            discriminator.error_mean.fill_(float(torch.rand((), generator=generator)) * 3)
            discriminator.error_std.fill_(0.5 + float(torch.rand((), generator=generator)))
            discriminator.num_updates.fill_(1)


def small_config(**overrides: object) -> ClareConfig:
    """Small modules on every projection and AdaLN layer, so the tests see layers that expand and link."""
    return ClareConfig(
        **{
            "layer_kind": "projections_adaln",
            "adapter_width": 32,
            "discriminator_hidden": (16, 4, 16),
            **overrides,
        }
    )
