"""Latency of CLARE's routing as stages accumulate, relative to the base policy (``make bench``).

For 1, 10 and 40 synthesised stages (``--stages 40 200 500`` for a long life; adapters and
discriminators of the preset's sizes, random weights, no training) it times
``predict_action_chunk`` at batch 1 and 64 and divides by the base policy's latency measured in the
same run. Beside it runs the reference implementation's scheme:
samples one by one, re-routed at every integration step. Targets, by the ratio of medians at batch 1
with the default CLARE configuration (``--clare small``): <= 1.05x at 40 and 200 stages, <= 1.10x at
500 (``TARGETS``). Each row also says how often routing's certificate fell back to computing
discriminators alone (near ties, ``clare.continual.stack``), counted on one untimed call.

Where the time goes at batch 1 on a CPU: memory traffic, not arithmetic. The one routing call per
observation reads every discriminator of every layer, so it grows with the stages and with the
discriminators' size (the paper preset's D-256-128-256-D ones dwarf a small base: ~70M parameters at
40 stages). The base computes the AdaLN modulation of all integration steps in one call per chunk, so
the chosen AdaLN adapters also run once per chunk, and routing once per observation keeps the
discriminators' cost independent of the number of steps too.

    OMP_NUM_THREADS=1 python benchmarks/routing_overhead.py [--preset small] [--camera 96 0] [--json out.json]

For a tighter figure on the headline row alone: ``--camera 0 --clare small --stages 40
--batches 1 --repeats 300``; for a long life ``--camera 0 --clare small --stages 40 200 500
--batches 1 64``.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

import clare.continual.stack as stack_module
from clare.continual import ClareConfig, ClarePolicy, LayerDecisionPlan
from clare.continual.stack import StackedDiscriminators
from clare.data import FeatureSchema
from clare.policy import FlowMatchingPolicy, PolicyConfig

STAGES = (1, 10, 40)
BATCHES = (1, 64)
TARGETS = {40: 1.05, 200: 1.05, 500: 1.10}  # CLARE / base, ratio of the medians, batch 1, by stages


def make_base(preset: str, camera: int) -> FlowMatchingPolicy:
    cameras = {"front": (camera, camera)} if camera else {}
    schema = FeatureSchema(state_dim=8, action_dim=4, cameras=cameras)
    config = PolicyConfig.preset(preset, schema, text_encoder="hashed")
    return FlowMatchingPolicy(config).eval()


OBSERVATIONS = 16  # distinct states per batch size, taken in turn: a robot's state changes every call


class Observations:
    """Batches of one size taken in turn, as a robot sends them: the state changes every call and the
    instruction stays (row i asks for ``task {i % 7}`` in every batch). Routing's cost depends on the
    input: where two discriminators' errors lie within rounding of each other, the certificate has
    them compute their errors alone (``clare.continual.stack``), so one repeated input would time
    either that fallback on every call or on none."""

    def __init__(self, base: FlowMatchingPolicy, size: int) -> None:
        self.batches = [make_batch(base, size, seed=size * 1000 + k) for k in range(OBSERVATIONS)]
        self.turn = 0

    def next(self) -> dict:
        self.turn = (self.turn + 1) % len(self.batches)
        return self.batches[self.turn]


def make_batch(base: FlowMatchingPolicy, size: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    schema = base.config.schema
    batch: dict = {
        "observation.state": torch.from_numpy(rng.normal(size=(size, schema.state_dim)).astype(np.float32)),
        "task": [f"task {i % 7}" for i in range(size)],
    }
    for cam, (h, w) in schema.cameras.items():
        batch[schema.image_key(cam)] = torch.from_numpy(rng.integers(0, 256, (size, h, w, 3), dtype=np.uint8))
    return batch


def synthesize_stages(model: ClarePolicy, stages: int, seed: int) -> None:
    """Grow ``stages`` stages: the shallowest layer always expands, each other layer with p=0.3."""
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        for _ in range(stages):
            stage = model.num_stages + 1
            plans = {}
            for index, layer in enumerate(model.expandable()):
                if index == 0 or not layer.adapters or rng.random() < 0.3:
                    plans[layer.name] = LayerDecisionPlan(True, len(layer.adapters), "synthetic")
                else:
                    plans[layer.name] = LayerDecisionPlan(
                        False, int(rng.integers(len(layer.adapters))), "synthetic"
                    )
            model.grow(stage, plans)
            for layer in model.expandable():
                for k in layer.adapters_of_stage(stage):
                    for p in layer.adapters[k].parameters():
                        p.normal_(0.0, 0.02)
                discriminator = layer.discriminator_of(stage)
                discriminator.error_mean.fill_(float(rng.uniform(1, 3)))
                discriminator.error_std.fill_(float(rng.uniform(0.5, 1)))


def synthetic_policy(stages: int, with_plain: bool = False) -> tuple[ClarePolicy, FlowMatchingPolicy | None]:
    """The diagnostics' model: the small default over the small base, camera 0, ``stages`` synthetic
    stages (``synthesize_stages``), the seeds fixed; with ``with_plain`` also a copy of the base without
    CLARE, made before the stages (so the stages are those the diagnostics measured with it)."""
    torch.manual_seed(0)
    base = make_base("small", 0)
    plain = None
    if with_plain:
        plain = make_base("small", 0)
        plain.load_state_dict(base.state_dict())
    model = ClarePolicy(base, ClareConfig.preset("small"))
    synthesize_stages(model, stages, seed=stages)
    return model, plain


def stacks_with_kernels() -> list[StackedDiscriminators]:
    """Every stack in this process whose native kernel is prepared (after a first act)."""
    with warnings.catch_warnings():  # isinstance on some of torch's module objects warns
        warnings.simplefilter("ignore", FutureWarning)
        found = [o for o in gc.get_objects() if isinstance(o, StackedDiscriminators) and o._cache is not None]
    return [stack for stack in found if stack._cache.kernel is not None]


@dataclass
class Timing:
    """Fastest and median of one run's repeats, in CPU seconds of this process and in wall seconds."""

    cpu: float
    cpu_median: float
    wall: float
    wall_median: float


def paired_times(runs: list[Callable[[], object]], repeats: int, warmup: int = 3) -> list[Timing]:
    """Each run timed ``repeats`` times in turns, after ``warmup`` untimed turns.

    Taking turns, in a rotating order, makes a busy machine slow the runs alike. CPU time
    (``time.process_time``) leaves out the time the process waits for a core, which on a shared
    machine swamps wall time; the fastest repeat is the headline, the median is reported beside it.
    """
    for _ in range(warmup):
        for run in runs:
            run()
    cpu: list[list[float]] = [[] for _ in runs]
    wall: list[list[float]] = [[] for _ in runs]
    for turn in range(repeats):
        for offset in range(len(runs)):
            index = (offset + turn) % len(runs)  # each run goes first as often as the others
            began_cpu, began_wall = time.process_time(), time.perf_counter()
            runs[index]()
            wall[index].append(time.perf_counter() - began_wall)
            cpu[index].append(time.process_time() - began_cpu)
    return [
        Timing(min(c), statistics.median(c), min(w), statistics.median(w))
        for c, w in zip(cpu, wall, strict=True)
    ]


@contextmanager
def counting_fallbacks() -> Iterator[dict[str, int]]:
    """Count routing's certified calls, those that fell back, and the discriminators that then
    computed their errors alone."""
    counts = {"calls": 0, "fallbacks": 0, "recomputed": 0}
    certified, certify = StackedDiscriminators.certified, stack_module._certify

    def counted_calls(self, x, segments):  # type: ignore[no-untyped-def]
        counts["calls"] += len(segments)  # one certified decision per layer
        return certified(self, x, segments)

    def counted(errors, bounds, x, members):  # type: ignore[no-untyped-def]
        result = certify(errors, bounds, x, members)
        if result is not errors:
            counts["fallbacks"] += 1
            counts["recomputed"] += int((result != errors).any(1).sum())
        return result

    StackedDiscriminators.certified = counted_calls  # type: ignore[method-assign]
    stack_module._certify = counted
    try:
        yield counts
    finally:
        StackedDiscriminators.certified = certified  # type: ignore[method-assign]
        stack_module._certify = certify


def commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def reference_scheme(model: ClarePolicy, batch: dict, seed: int) -> torch.Tensor:
    """One sample at a time, with no routing session and one ``velocity`` call per integration step:
    every AdaLN layer re-routes at every step, as the reference implementation does."""
    base = model.base
    size = batch["observation.state"].shape[0]
    steps = base.config.num_inference_steps
    generator = torch.Generator().manual_seed(seed)
    noise = torch.randn((size, base.config.chunk_size, base.config.schema.action_dim), generator=generator)
    chunks = []
    with torch.no_grad():
        for i in range(size):
            obs = base.encode_observation({k: v[i : i + 1] for k, v in batch.items()})
            x = noise[i : i + 1]
            for k in range(steps):
                x = x + base.velocity(x, torch.full((1,), k / steps), obs) / steps
            chunks.append(base.normalizer.unaction(x))
    return torch.cat(chunks)


def forced_chunk(model: ClarePolicy, links: dict[str, int], batch: dict) -> torch.Tensor:
    """The chunk with one stage's adapters forced: CLARE's cost without the discriminators."""
    with model.forced_routing(links):
        return model.predict_action_chunk(batch, seed=0)


def measure(
    preset: str,
    camera: int,
    clare: str,
    repeats: int,
    stage_counts: tuple[int, ...] = STAGES,
    batch_sizes: tuple[int, ...] = BATCHES,
) -> list[dict]:
    base = make_base(preset, camera)
    plain = make_base(preset, camera)  # an unwrapped copy with the same weights: the baseline
    plain.load_state_dict(base.state_dict())
    model = ClarePolicy(base, ClareConfig.preset(clare))
    batches = {size: Observations(base, size) for size in batch_sizes}
    rows = []
    grown = 0
    for stages in tqdm(stage_counts, desc=f"camera={camera} clare={clare}"):
        synthesize_stages(model, stages - grown, seed=stages)
        grown = stages
        links = model.stage_links(stages)
        for size, observations in batches.items():
            with counting_fallbacks() as fallbacks:
                model.predict_action_chunk(observations.next(), seed=0)
            load_before = os.getloadavg()[0]
            plain_t, clare_t, forced_t = paired_times(
                [
                    lambda o=observations: plain.predict_action_chunk(o.next(), seed=0),
                    lambda o=observations: model.predict_action_chunk(o.next(), seed=0),
                    lambda o=observations, f=links: forced_chunk(model, f, o.next()),
                ],
                repeats if size == 1 else max(3, repeats // 8),
            )
            (reference_t,) = paired_times(
                [lambda o=observations: reference_scheme(model, o.next(), 0)], 1 if size > 1 else 5, warmup=1
            )
            rows.append(
                {
                    "camera": camera,
                    "clare": clare,
                    "stages": stages,
                    "adapters": sum(len(layer.adapters) for layer in model.expandable()),
                    "discriminator_params": sum(
                        p.numel() for layer in model.expandable() for p in layer.discriminators.parameters()
                    ),
                    "batch": size,
                    "base_ms": 1e3 * plain_t.cpu,
                    "clare_ms": 1e3 * clare_t.cpu,
                    "clare_ratio": clare_t.cpu / plain_t.cpu,
                    "clare_ratio_median": clare_t.cpu_median / plain_t.cpu_median,
                    "clare_ratio_wall": clare_t.wall / plain_t.wall,
                    "forced_ratio": forced_t.cpu / plain_t.cpu,
                    "reference_ms": 1e3 * reference_t.cpu,
                    "reference_ratio": reference_t.cpu / plain_t.cpu,
                    "certified_calls": fallbacks["calls"],
                    "fallback_calls": fallbacks["fallbacks"],
                    "recomputed_discriminators": fallbacks["recomputed"],
                    "load_before": load_before,
                    "load_after": os.getloadavg()[0],
                }
            )
    return rows


HEADER = (
    "camera",
    "clare",
    "stages",
    "adapters",
    "disc Mparams",
    "batch",
    "base ms",
    "clare ms",
    "ratio",
    "(median)",
    "(wall)",
    "no-disc ratio",
    "ref ms",
    "ref ratio",
    "fallbacks",
    "load",
)


def table_row(r: dict) -> tuple:
    return (
        r["camera"],
        r["clare"],
        r["stages"],
        r["adapters"],
        f"{r['discriminator_params'] / 1e6:.2f}",
        r["batch"],
        f"{r['base_ms']:.2f}",
        f"{r['clare_ms']:.2f}",
        f"{r['clare_ratio']:.3f}",
        f"{r['clare_ratio_median']:.3f}",
        f"{r['clare_ratio_wall']:.3f}",
        f"{r['forced_ratio']:.3f}",
        f"{r['reference_ms']:.2f}",
        f"{r['reference_ratio']:.2f}",
        f"{r['fallback_calls']}/{r['certified_calls']}",
        f"{r['load_before']:.1f}-{r['load_after']:.1f}",
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", help="policy preset (tiny, small, paper)")
    parser.add_argument(
        "--camera", type=int, nargs="+", default=[96, 0], help="camera sizes in pixels; 0 for state only"
    )
    parser.add_argument("--clare", nargs="+", default=["small", "paper"], help="CLARE presets to measure")
    parser.add_argument("--stages", type=int, nargs="+", default=list(STAGES), help="stage counts to grow")
    parser.add_argument("--batches", type=int, nargs="+", default=list(BATCHES), help="batch sizes to time")
    parser.add_argument("--repeats", type=int, default=30, help="timed repeats at batch 1 (an eighth above)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)
    if args.repeats <= 0 or args.threads <= 0 or any(c < 0 for c in args.camera):
        parser.error("--repeats and --threads must be positive and --camera sizes not negative")
    if min(args.stages) <= 0 or min(args.batches) <= 0 or args.stages != sorted(set(args.stages)):
        parser.error("--stages must be increasing positive counts and --batches positive sizes")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = [
        row
        for camera in args.camera
        for clare in args.clare
        for row in measure(args.preset, camera, clare, args.repeats, tuple(args.stages), tuple(args.batches))
    ]
    print(
        f"policy preset={args.preset} threads={args.threads} batch sizes={args.batches}; "
        "ms are CPU time of the fastest repeat; ratio = CLARE / base (median and wall-clock beside it); "
        "no-disc ratio = CLARE with one stage's adapters forced (no discriminators run) / base"
    )
    print(" ".join(f"{h:>12}" for h in HEADER))
    for r in rows:
        print(" ".join(f"{v:>12}" for v in table_row(r)))
    print("fallbacks: certified routing calls that computed near-tied discriminators alone / all")
    for r in rows:
        target = TARGETS.get(r["stages"])
        if target is not None and r["batch"] == 1:
            verdict = "meets" if r["clare_ratio_median"] <= target else "misses"
            print(
                f"camera={r['camera']}px clare={r['clare']}, {r['stages']} stages, batch 1: "
                f"{r['clare_ratio_median']:.3f}x the base by medians, {r['clare_ratio']:.3f}x on the "
                f"fastest repeat ({verdict} {target:.2f}x by medians)"
            )
    if args.json is not None:
        settings = {k: str(v) for k, v in vars(args).items()}
        args.json.write_text(json.dumps({"args": settings, "commit": commit(), "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
