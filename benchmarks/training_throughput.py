"""Training throughput (samples/s) of every continual-learning method on one stage, side by side.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/training_throughput.py [--methods clare,seqfft,er]
[--steps 60] [--profile clare]``. Each method learns two stages of random Meta-World-shaped
demonstrations (39-d state, 4-d actions, chunks of 16) on the same randomly initialised ``small``
base, so experience replay's second stage mixes in its buffer as it does in the benchmark; the table
gives stage 2's rate from the shared training loop (``clare.finetune.train``) and, for CLARE, the
seconds of each stage phase. ``--profile METHOD`` prints the operators that took the most CPU time
in that method's second stage, the measurement behind "no waste left" or a fix. Rates are relative:
compare methods within one run, and read them with the machine's load printed beside them.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from clare.baselines.registry import METHODS, MethodSettings, make_method
from clare.data import Episode, EpisodeDataset, FeatureSchema
from clare.policy import FlowMatchingPolicy, PolicyConfig
from clare.policy.normalize import NormalizationStats

SCHEMA = FeatureSchema(39, 4)
EPISODES = 20
EPISODE_LENGTH = 150


def stage_dataset(stage: int) -> EpisodeDataset:
    """Twenty random episodes with one instruction, different for each stage."""
    rng = np.random.default_rng(stage)
    episodes = [
        Episode(
            task=f"task number {stage}",
            state=rng.normal(size=(EPISODE_LENGTH, SCHEMA.state_dim)).astype(np.float32),
            action=rng.uniform(-1, 1, size=(EPISODE_LENGTH, SCHEMA.action_dim)).astype(np.float32),
            images={},
        )
        for _ in range(EPISODES)
    ]
    return EpisodeDataset(schema=SCHEMA, episodes=episodes, fps=15)


def measure(method_name: str, steps: int, batch_size: int, profile: bool) -> dict[str, object]:
    """Stage 2's samples/s and phase seconds for ``method_name``; the profile table when asked."""
    first, second = stage_dataset(1), stage_dataset(2)
    config = PolicyConfig.preset("small", SCHEMA, text_encoder="hashed")
    torch.manual_seed(0)
    base = FlowMatchingPolicy(config, NormalizationStats.from_dataset(first))
    method = make_method(method_name, base, MethodSettings(steps=steps, seed=0, batch_size=batch_size))
    method.learn_stage(first, 1)
    began = time.perf_counter()
    if profile:
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            info = method.learn_stage(second, 2)
    else:
        info = method.learn_stage(second, 2)
    row: dict[str, object] = {
        "stage_seconds": time.perf_counter() - began,
        "samples_per_second": info.get("samples_per_second"),
        "phases": {k: v for k, v in (info.get("timings") or {}).items() if k != "adapter_samples_per_second"},
    }
    if profile:
        row["profile"] = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default="clare,seqfft,er,er_bounded,per_task_ref")
    parser.add_argument("--steps", type=int, default=60, help="optimisation steps per stage")
    parser.add_argument("--batch-size", type=int, default=32, help="the benchmark runner's batch")
    parser.add_argument("--profile", default=None, help="a method whose second stage to profile")
    args = parser.parse_args()
    names = [name.strip() for name in args.methods.split(",") if name.strip()]
    unknown = sorted(set(names) - set(METHODS))
    if unknown:
        parser.error(f"unknown methods {unknown}; choose from {', '.join(METHODS)}")
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    load_before = os.getloadavg()
    rows = {name: measure(name, args.steps, args.batch_size, name == args.profile) for name in names}
    load_after = os.getloadavg()
    print(
        f"\ntraining throughput, small preset, state, batch {args.batch_size}, {args.steps} steps per stage, "
        f"{torch.get_num_threads()} torch thread(s); load average {load_before[0]:.2f} before, "
        f"{load_after[0]:.2f} after, {os.cpu_count()} CPUs"
    )
    print(f"{'method':<14}{'samples/s':>11}{'stage (s)':>11}  phases (s)")
    for name, row in rows.items():
        rate = "-" if row["samples_per_second"] is None else f"{row['samples_per_second']:.0f}"
        phases = ", ".join(f"{k} {v:.1f}" for k, v in row["phases"].items())  # type: ignore[union-attr]
        print(f"{name:<14}{rate:>11}{row['stage_seconds']:>11.1f}  {phases}")
    for name, row in rows.items():
        if "profile" in row:
            print(f"\nprofile of {name}, stage 2:\n{row['profile']}")


if __name__ == "__main__":
    main()
