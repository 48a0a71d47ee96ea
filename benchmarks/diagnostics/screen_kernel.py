# ruff: noqa: E402
"""The kernel's calls alone, with the float16 screen and without (issue 29).

Records every kernel call of 16 acts on the benchmark's synthetic model (random states, one
instruction), prepares each stack's kernel a second time without its screen, and replays the last
eight acts' calls in order on both, in alternating turns, the caches flushed before each turn (as the
base's forward between two acts evicts them); then per stack, and hot. Milliseconds per act.
Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/diagnostics/screen_kernel.py STAGES [TURNS]
"""

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch

torch.set_num_threads(1)
import routing_overhead as ro

from clare.continual import native

stages = int(sys.argv[1])
turns = int(sys.argv[2]) if len(sys.argv) > 2 else 200
model, _ = ro.synthetic_policy(stages)
obs = ro.Observations(model.base, 1)
calls = []
original = native.Prepared.__call__


def recording(self, x, ends, cached=True):
    calls.append((self, x.clone(), ends))
    return original(self, x, ends, cached)


native.Prepared.__call__ = recording
for _ in range(16):
    model.predict_action_chunk(obs.next(), seed=0)
native.Prepared.__call__ = original
per_act = len(calls) // 16
last = calls[-8 * per_act :]
stacks = ro.stacks_with_kernels()
without = {}
for stack in stacks:
    saved, native.SCREEN_MIN_BYTES = native.SCREEN_MIN_BYTES, 1 << 62
    without[id(stack._cache.kernel)] = stack._kernel(stack._cache)
    native.SCREEN_MIN_BYTES = saved
flush = torch.ones(64 << 18)  # 64 MB, twice the L3


def timed(replay: list, acts: int, flushed: bool) -> tuple[list[float], list[float]]:
    screened, plain = [], []
    for turn in range(turns):
        for which in (0, 1) if turn % 2 else (1, 0):
            if flushed:
                flush.sum()
            began = time.perf_counter()
            for kernel, x, ends in replay:
                (kernel if which == 0 else without[id(kernel)])(x, ends)
            (screened if which == 0 else plain).append((time.perf_counter() - began) / acts * 1e3)
    return screened, plain


def line(name: str, times: tuple[list[float], list[float]]) -> str:
    (s, p) = times
    return (
        f"{name}: screen median {statistics.median(s):.3f} ms, float32 {statistics.median(p):.3f}; "
        f"fastest {min(s):.3f} / {min(p):.3f}"
    )


print(line(f"{stages} stages, all {per_act} calls of an act, flushed", timed(last, 8, True)))
for stack in stacks:
    kernel = stack._cache.kernel
    if kernel.screen is None:
        continue
    mine = [c for c in last if c[0] is kernel]
    width, count, columns, _, _ = kernel.head
    name = f"stack of {count} ({width} wide, {stack.panel.numel() * 4 / 1e6:.1f} MB)"
    print(line(name + ", flushed", timed(mine, 8, True)))
    print(line(name + ", hot", timed(mine, 8, False)))
    print(f"  scored from float32 per call: {[kernel(x, e).exact for _, x, e in mine]}")
