"""Latency of FlowMatchingPolicy.predict_action_chunk (batch 1 and 64) and training samples/s per preset.

Run: ``.venv/bin/python benchmarks/policy_inference.py [--obs state|rgb] [--presets ...] [--threads N]``.
Inputs are Meta-World shaped (state: 39-d state; rgb: one 64x64 camera plus 18-d proprioception),
4-d actions, chunks of 16, K=10 Euler steps; weights are random, which does not change the cost.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from tqdm import tqdm

from clare.data import FeatureSchema
from clare.policy import FlowMatchingPolicy, PolicyConfig

SCHEMAS = {"state": FeatureSchema(39, 4), "rgb": FeatureSchema(18, 4, {"corner3": (64, 64)})}


def make_batch(schema: FeatureSchema, size: int, horizon: int) -> dict:
    batch = {
        "observation.state": torch.randn(size, schema.state_dim),
        "task": ["hammer a nail", "push the puck past the wall"] * (size // 2)
        + ["close the faucet"] * (size % 2),
        "action": torch.randn(size, horizon, schema.action_dim),
        "action_is_pad": torch.zeros(size, horizon, dtype=torch.bool),
    }
    for cam, (h, w) in schema.cameras.items():
        batch[schema.image_key(cam)] = torch.randint(0, 256, (size, h, w, 3), dtype=torch.uint8)
    return batch


def median_seconds(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """The median of ``repeats`` timed calls of ``fn``, after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(preset: str, obs: str, architecture: str, repeats: int, train_steps: int) -> dict[str, float]:
    schema = SCHEMAS[obs]
    config = PolicyConfig.preset(preset, schema, architecture=architecture, text_encoder="hashed")
    policy = FlowMatchingPolicy(config).eval()
    small, large = make_batch(schema, 1, config.chunk_size), make_batch(schema, 64, config.chunk_size)
    row = {
        "params_m": policy.num_parameters() / 1e6,
        "b1_ms": 1e3 * median_seconds(lambda: policy.predict_action_chunk(small, seed=0), repeats),
        "b64_ms": 1e3
        * median_seconds(lambda: policy.predict_action_chunk(large, seed=0), max(1, repeats // 4)),
    }
    policy.train()
    optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)

    def step() -> None:
        loss, _ = policy(large)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    step()
    start = time.perf_counter()
    for _ in range(train_steps):
        step()
    row["train_samples_s"] = train_steps * 64 / (time.perf_counter() - start)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--obs", choices=sorted(SCHEMAS), default="state")
    parser.add_argument("--presets", default="tiny,small,paper")
    parser.add_argument("--architecture", choices=["dit_dec", "dit_encdec"], default="dit_dec")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--train-steps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    torch.manual_seed(0)
    rows = {}
    for preset in tqdm(presets, desc="presets"):
        rows[preset] = measure(preset, args.obs, args.architecture, args.repeats, args.train_steps)
    print(
        f"\npredict_action_chunk, {args.architecture}, obs={args.obs}, H=16, K=10, "
        f"{torch.get_num_threads()} CPU threads"
    )
    print(f"{'preset':<8}{'params (M)':>12}{'batch 1 (ms)':>14}{'batch 64 (ms)':>15}{'train samples/s':>17}")
    for preset, row in rows.items():
        print(
            f"{preset:<8}{row['params_m']:>12.2f}{row['b1_ms']:>14.1f}{row['b64_ms']:>15.1f}"
            f"{row['train_samples_s']:>17.0f}"
        )


if __name__ == "__main__":
    main()
