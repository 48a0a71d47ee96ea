"""One CLARE stage (paper Algorithm 1): evidence, expansion, adapters on the flow loss, then discriminators.

The base policy's normalisation statistics stay as pre-training set them: every stage sees its data
through the same fixed normaliser, so features of old and new tasks live in one space and old
adapters keep receiving the inputs they were trained on.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from contextlib import nullcontext

import numpy as np
import torch

from clare.continual.config import ClareConfig
from clare.continual.discriminators import effective_std, near_constant
from clare.continual.expansion import LayerEvidence, plan_expansion
from clare.continual.policy import ClarePolicy
from clare.continual.record import LayerRecord, StageRecord, stage_warnings
from clare.data.episodes import EpisodeDataset
from clare.data.frames import ActionChunkFrames
from clare.finetune import LOSS_WINDOW, TrainingCheckpoint, TrainOutcome, TrainSettings, train
from clare.progress import ProgressFn


def stage_seed(seed: int, stage: int, phase: int) -> int:
    """The seed of one phase of one stage: a function of the run's seed and the stage alone, so a
    stage trains alike whatever happened before it (and a resumed run draws what a whole one would)."""
    return (seed * 1000 + stage) * 10 + phase


def _device(model: ClarePolicy) -> torch.device:
    return next(model.base.parameters()).device


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _report(progress: ProgressFn | None, phase: str, step: int, total: int, loss: float) -> None:
    if progress is not None:
        progress(phase, step, total, loss)


@torch.no_grad()
def collect_features(
    model: ClarePolicy,
    frames: ActionChunkFrames,
    indices: np.ndarray,
    config: ClareConfig,
    links: Mapping[str, int] | None = None,
    progress: ProgressFn | None = None,
    phase: str = "features",
) -> dict[str, torch.Tensor]:
    """Each layer's input on its routing call, for the given frames, under ``links`` (or autonomous routing).

    One integration step suffices: the routing call is the first, and its input does not depend on
    how many steps follow.
    """
    routing = model.forced_routing(links) if links is not None else nullcontext()
    device = _device(model)
    starts = range(0, len(indices), config.feature_batch)
    with routing, model.capturing() as captured:
        for step, start in enumerate(starts, 1):
            batch = _to_device(frames.batch(indices[start : start + config.feature_batch]), device)
            with model.routing_session():
                model.base.predict_action_chunk(batch, seed=config.seed, num_inference_steps=1)
            _report(progress, phase, step, len(starts), float("nan"))
    missing = [name for name, parts in captured.items() if not parts]
    if missing:
        raise RuntimeError(f"expandable layers never ran during feature capture: {missing}")
    return {name: torch.cat(parts) for name, parts in captured.items()}


@torch.no_grad()
def _evidence(
    model: ClarePolicy, features: dict[str, torch.Tensor], config: ClareConfig
) -> dict[str, LayerEvidence]:
    """What every existing discriminator says about the new stage's features (Eq. 6, Eq. 7)."""
    evidence = {}
    absolute = config.z_score == "absolute"
    for layer in model.expandable():
        if not layer.discriminators:
            evidence[layer.name] = LayerEvidence([], [], [], len(layer.adapters))
            continue
        stack = layer.stacked()
        x = features[layer.name]
        errors = torch.cat(
            [stack.errors(x[i : i + config.feature_batch]) for i in range(0, len(x), config.feature_batch)], 1
        )
        z = stack.z_scores(errors, config.std_floor_ratio, absolute)
        evidence[layer.name] = LayerEvidence(
            z_scores=z.mean(1).tolist(),
            mean_errors=errors.mean(1).tolist(),
            links=list(layer.links),
            num_adapters=len(layer.adapters),
            near_constant=bool(near_constant(errors.mean(1), errors.std(1, unbiased=False)).all()),
        )
    return evidence


def _train_adapters(
    model: ClarePolicy,
    frames: ActionChunkFrames,
    stage: int,
    config: ClareConfig,
    progress: ProgressFn | None,
    checkpoint: TrainingCheckpoint | None = None,
) -> TrainOutcome:
    """Phase 1: only the stage's new adapters learn, on the flow loss, under the stage's links, in
    the loop every baseline uses. With ``checkpoint`` it resumes from the last state that fits."""
    params = [
        p
        for k, module in model.stage_modules(stage).items()
        if ".adapters." in k
        for p in module.parameters()
    ]
    settings = TrainSettings(
        steps=config.adapter_steps,
        batch_size=config.adapter_batch,
        lr=config.adapter_lr,
        weight_decay=0.0,
        grad_clip=config.grad_clip,
        seed=stage_seed(config.seed, stage, 1),
    )
    device = _device(model)

    def sample(rng: np.random.Generator, size: int) -> dict:
        return _to_device(frames.batch(rng.integers(0, len(frames), size=size)), device)

    with model.forced_routing(model.stage_links(stage)):
        return train(model, sample, params, settings, progress, "adapters", checkpoint=checkpoint)


def _train_discriminators(
    model: ClarePolicy,
    features: dict[str, torch.Tensor],
    stage: int,
    config: ClareConfig,
    progress: ProgressFn | None,
) -> dict[str, float]:
    """Phase 2: only the new discriminators learn, on reconstruction of the stage's own features
    (captured under the stage's links). Their statistics are then the exact mean and standard
    deviation of the final weights' errors on all those features."""
    discriminators = {layer.name: layer.discriminator_of(stage) for layer in model.expandable()}
    params = [p for d in discriminators.values() for p in d.parameters()]
    for p in params:
        p.requires_grad_(True)
    optimizer = torch.optim.Adam(params, lr=config.discriminator_lr)
    rng = np.random.default_rng(stage_seed(config.seed, stage, 2))
    num = len(next(iter(features.values())))
    history: dict[str, list[float]] = {name: [] for name in discriminators}
    try:
        for step in range(1, config.discriminator_steps + 1):
            index = torch.from_numpy(rng.integers(0, num, size=config.discriminator_batch))
            total = 0.0
            optimizer.zero_grad(set_to_none=True)
            for name, discriminator in discriminators.items():
                errors = discriminator.error(features[name][index.to(features[name].device)])
                loss = errors.mean()
                loss.backward()
                history[name].append(float(loss.detach()))
                total += history[name][-1]
            optimizer.step()
            if progress is not None:
                progress("discriminators", step, config.discriminator_steps, total / len(discriminators))
    finally:
        for p in params:
            p.requires_grad_(False)
            p.grad = None
    with torch.no_grad():
        for name, discriminator in discriminators.items():
            x = features[name]
            errors = torch.cat(
                [
                    discriminator.error(x[i : i + config.feature_batch])
                    for i in range(0, num, config.feature_batch)
                ]
            )
            discriminator.set_statistics(errors, x)
    for layer in model.expandable():
        layer.invalidate()
    return {name: float(np.mean(values[-LOSS_WINDOW:])) for name, values in history.items()}


def run_stage(
    model: ClarePolicy,
    dataset: EpisodeDataset,
    config: ClareConfig | None = None,
    progress: ProgressFn | None = None,
    checkpoint: TrainingCheckpoint | None = None,
) -> StageRecord:
    """Learn ``dataset`` as the model's next stage; everything that existed before stays bit-identical.

    ``config`` may change training settings (steps, rates, gamma) but not the modules' shapes. On
    any failure the stage's new modules are removed again, so the model is as it was. With
    ``checkpoint``, adapter training saves its state when ``checkpoint.due(step)`` and resumes from
    ``checkpoint.load()`` (a state of this stage under the same settings), giving the same result.
    """
    config = config or model.config
    changed = [k for k, v in config.structure().items() if model.config.structure()[k] != v]
    if changed:
        raise ValueError(f"run_stage config differs from the model's in structural fields {changed}")
    dataset.validate()
    if dataset.schema != model.base.config.schema:
        raise ValueError(
            f"dataset schema {dataset.schema} does not match the policy's {model.base.config.schema}"
        )
    frames = ActionChunkFrames(dataset, model.base.config.chunk_size)
    stage = model.num_stages + 1
    rng = np.random.default_rng(stage_seed(config.seed, stage, 0))
    count = min(len(frames), config.max_feature_frames)
    indices = np.sort(rng.choice(len(frames), size=count, replace=False))
    timings: dict[str, float] = {}
    was_training = model.training
    model.eval()
    began = clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = now - clock
        clock = now

    evidence = (
        _evidence(model, collect_features(model, frames, indices, config, None, progress, "evidence"), config)
        if stage > 1
        else {layer.name: LayerEvidence([], [], [], 0) for layer in model.expandable()}
    )
    plans = plan_expansion(stage, evidence, config.gamma)
    lap("evidence")
    with torch.random.fork_rng(devices=[]):  # new modules' initial weights depend on the stage alone
        torch.manual_seed(stage_seed(config.seed, stage, 3))
        model.grow(stage, plans)
    try:
        outcome = _train_adapters(model, frames, stage, config, progress, checkpoint)
        lap("adapters")
        features = collect_features(model, frames, indices, config, model.stage_links(stage), progress)
        lap("features")
        discriminator_losses = _train_discriminators(model, features, stage, config, progress)
        lap("discriminators")
    except BaseException:
        model.shrink(stage)
        raise
    finally:
        model.train(was_training)
    timings["total"] = time.perf_counter() - began
    timings["adapter_samples_per_second"] = outcome.samples_per_second
    if outcome.resumed_after_step is not None:
        timings["resumed_after_step"] = outcome.resumed_after_step
    sizes = model.stage_parameters(stage)
    layers = []
    for layer in model.expandable():
        discriminator = layer.discriminator_of(stage)
        ev = evidence[layer.name]
        layers.append(
            LayerRecord(
                name=layer.name,
                z_scores=list(ev.z_scores),
                mean_errors=list(ev.mean_errors),
                expanded=plans[layer.name].expand,
                reason=plans[layer.name].reason,
                adapter=layer.link_of(stage),
                discriminator=stage - 1,
                links=list(layer.links),
                adapter_parameters=sizes[layer.name][0],
                discriminator_parameters=sizes[layer.name][1],
                discriminator_loss=discriminator_losses[layer.name],
                error_mean=float(discriminator.error_mean),
                error_std=float(discriminator.error_std),
                error_std_effective=float(
                    effective_std(discriminator.error_mean, discriminator.error_std, config.std_floor_ratio)
                ),
                near_constant=bool(near_constant(discriminator.error_mean, discriminator.error_std)),
                prior_statistics=[
                    [float(d.error_mean), float(d.error_std)]
                    for d in (layer.discriminator_of(j) for j in range(1, stage))
                ],
            )
        )
    with torch.no_grad():
        states = torch.from_numpy(np.concatenate([episode.state for episode in dataset.episodes]))
        device = next(model.base.parameters()).device
        extent = model.base.normalizer.state(states.to(device).float()).abs().amax(0).cpu().tolist()
    return StageRecord(
        stage,
        dataset.tasks,
        len(frames),
        layers,
        timings,
        outcome.loss,
        config.z_score,
        stage_warnings(layers, extent),
    )
