"""How well CLARE's novelty score tells learned tasks from new ones, measured on simulator frames.

Four sets of frames, all from fresh scripted episodes (seeds no stage trained on):

- seen: tasks the model learned, with their own instructions;
- unseen: tasks no stage taught (at least five);
- reworded: the seen frames again, with other wordings of their instructions (``REWORDINGS``); these
  are not new tasks, so they should neither be flagged as novel nor be routed differently;
- new instruction: the seen frames again, each with the instruction of a never-taught task (the
  unseen tasks' instructions in turn): familiar frames, a task nobody taught, to be flagged.

The result holds the AUROC of novelty for seen against unseen frames, the share of each set flagged
at the documented threshold (and at others), the share whose combined z-score reaches each of a grid
of values (what calibrating ``ClareConfig.novelty_z`` reads: novelty is 0.5 where z = novelty_z),
quantiles per task, routing accuracy of the seen frames and how often a reworded frame is routed
exactly like its original.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from clare.continual import ClareConfig, ClarePolicy
from clare.continual.checkpoint import STAGE_MANIFEST, load_stages
from clare.continual.novelty import NOVELTY_THRESHOLD  # the documented operating point: z = novelty_z
from clare.data.frames import ActionChunkFrames
from clare.policy import FlowMatchingPolicy
from clare.sim.demos import generate_demos
from clare.sim.tasks import CW10, PRETRAIN_ALL, REWORDINGS, ObsConfig, get_task

THRESHOLDS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
Z_GRID = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 15.0, 20.0, 30.0)
MIN_UNSEEN = 5


@dataclass
class Frames:
    """Novelty and routing of one task's frames under one instruction."""

    task: str
    instruction: str
    novelty: np.ndarray
    z: np.ndarray  # the combined z-score the novelty squashes
    adapters: dict[str, np.ndarray]


def auroc(negative: Sequence[float], positive: Sequence[float]) -> float:
    """P(a positive scores above a negative), ties counted half (the Mann-Whitney statistic)."""
    neg, pos = np.sort(np.asarray(negative, float)), np.asarray(positive, float)
    if not len(neg) or not len(pos):
        raise ValueError("AUROC needs at least one score on each side")
    below = np.searchsorted(neg, pos, side="left")
    equal = np.searchsorted(neg, pos, side="right") - below
    return float((below + 0.5 * equal).sum() / (len(neg) * len(pos)))


def load_run_model(state_dir: Path) -> tuple[ClarePolicy, dict[str, Any]]:
    """The CLARE model a ``clare bench run --keep-state`` left in ``state_dir``, and the run's settings."""
    from clare.bench.state import METHOD_DIR, RUN_FILE, RunState

    run = json.loads((state_dir / RUN_FILE).read_text())
    if run.get("method") != "clare":
        raise ValueError(f"{state_dir} is the state of a {run.get('method')} run; novelty needs a CLARE run")
    last = RunState(state_dir, run).last_stage()
    if last is None:
        raise ValueError(f"{state_dir} holds no finished stage")
    stages = state_dir / f"stage-{last}" / METHOD_DIR
    manifest = json.loads((stages / "stage-1" / STAGE_MANIFEST).read_text())
    base_dir = run.get("base")
    if not base_dir:
        raise ValueError(
            f"{state_dir}: the run pre-trained its own base; rerun it with --base to measure novelty"
        )
    model = ClarePolicy(
        FlowMatchingPolicy.from_pretrained(base_dir), ClareConfig.from_dict(manifest["config"])
    )
    load_stages(model, [stages / f"stage-{stage}" for stage in range(1, last + 1)])
    return model.eval(), {**run, "stages_done": last}


def _frames(
    model: ClarePolicy, task: str, instruction: str, obs: ObsConfig, episodes: int, seed: int, batch: int
) -> Frames:
    dataset = generate_demos(task, episodes, obs, seed=seed, progress=False)
    frames = ActionChunkFrames(dataset, model.base.config.chunk_size)
    novelty, z, adapters = [], [], {name: [] for name in model.layer_names}
    for start in range(0, len(frames), batch):
        part = frames.batch(np.arange(start, min(len(frames), start + batch)))
        part["task"] = [instruction] * len(part["task"])
        with torch.no_grad():
            _, report = model.predict_with_routing(part, seed=0, num_inference_steps=1)
        novelty.append(report.novelty().cpu().numpy())
        z.append(report.combined_z().cpu().numpy())
        for name, chosen in report.adapters().items():
            adapters[name].append(chosen.cpu().numpy())
    return Frames(
        task,
        instruction,
        np.concatenate(novelty),
        np.concatenate(z),
        {k: np.concatenate(v) for k, v in adapters.items()},
    )


def _summary(frames: Sequence[Frames], threshold: float) -> dict[str, Any]:
    scores = np.concatenate([f.novelty for f in frames])
    z = np.concatenate([f.z for f in frames])
    return {
        "frames": int(len(scores)),
        "flagged": float(np.mean(scores >= threshold)),
        "flagged_at": {f"{t:.1f}": float(np.mean(scores >= t)) for t in THRESHOLDS},
        "flagged_at_z": {f"{t:g}": float(np.mean(z >= t)) for t in Z_GRID},
        "quantiles": {q: float(np.quantile(scores, float(q))) for q in ("0.1", "0.5", "0.9")},
    }


def measure(
    model: ClarePolicy,
    learned: Sequence[str],
    unseen: Sequence[str],
    obs: ObsConfig,
    episodes: int = 5,
    seed: int = 900,
    threshold: float = NOVELTY_THRESHOLD,
    batch: int = 256,
) -> dict[str, Any]:
    """Novelty of seen, unseen and reworded frames (see the module docstring); JSON-ready."""
    if len(unseen) < MIN_UNSEEN:
        raise ValueError(f"need at least {MIN_UNSEEN} never-taught tasks, got {len(unseen)}")
    if set(unseen) & set(learned):
        raise ValueError(f"tasks {sorted(set(unseen) & set(learned))} were taught; they cannot be unseen")
    seen = [_frames(model, t, get_task(t).instruction, obs, episodes, seed, batch) for t in learned]
    new = [_frames(model, t, get_task(t).instruction, obs, episodes, seed, batch) for t in unseen]
    instructed = [
        _frames(
            model, original.task, get_task(unseen[i % len(unseen)]).instruction, obs, episodes, seed, batch
        )
        for i, original in enumerate(seen)
    ]
    reworded, alike = [], []
    for original in seen:
        for text in REWORDINGS.get(original.task, ()):
            other = _frames(model, original.task, text, obs, episodes, seed, batch)
            same = np.ones(len(other.novelty), dtype=bool)
            for name, chosen in other.adapters.items():
                same &= chosen == original.adapters[name]
            alike.append(same)
            reworded.append(other)
    correct = []
    for stage, frames in enumerate(seen, 1):
        right = np.ones(len(frames.novelty), dtype=bool)
        for name, link in model.stage_links(stage).items():
            right &= frames.adapters[name] == link
        correct.append(right)
    seen_scores = np.concatenate([f.novelty for f in seen])
    result: dict[str, Any] = {
        "threshold": threshold,
        "auroc": auroc(seen_scores, np.concatenate([f.novelty for f in new])),
        "auroc_reworded": auroc(seen_scores, np.concatenate([f.novelty for f in reworded]))
        if reworded
        else None,
        "seen": _summary(seen, threshold),
        "unseen": _summary(new, threshold),
        "reworded": _summary(reworded, threshold) if reworded else None,
        "new_instruction": _summary(instructed, threshold),
        "reworded_routed_alike": float(np.concatenate(alike).mean()) if alike else None,
        "median_gap_unseen_seen": float(
            np.median(np.concatenate([f.novelty for f in new])) - np.median(seen_scores)
        ),
        "seen_routing_accuracy": float(np.concatenate(correct).mean()),
        "learned_tasks": list(learned),
        "unseen_tasks": list(unseen),
        "per_task": {
            **{f"seen/{f.task}": float(np.median(f.novelty)) for f in seen},
            **{f"unseen/{f.task}": float(np.median(f.novelty)) for f in new},
            **{f"reworded/{f.task}/{f.instruction}": float(np.median(f.novelty)) for f in reworded},
            **{f"new_instruction/{f.task}/{f.instruction}": float(np.median(f.novelty)) for f in instructed},
        },
        "episodes_per_task": episodes,
        "seed": seed,
    }
    return result


def default_unseen(learned: Sequence[str], count: int = MIN_UNSEEN) -> list[str]:
    """CW10 tasks not learned, then tasks outside CW10, until ``count`` (in that order)."""
    pool = [t for t in CW10 if t not in learned] + [t for t in PRETRAIN_ALL if t not in learned]
    return pool[: max(count, len([t for t in CW10 if t not in learned]))]
