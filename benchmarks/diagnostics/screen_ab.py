# ruff: noqa: E402
"""The float16 screen against the float32 panel alone, paired in one process (issue 29).

Every stack the kernel scores is prepared twice, with its screen (``native.Screen``) and without, and
in rotating turns (``routing_overhead.paired_times``) on the benchmark's random states this times the
plain base, CLARE with the screen and CLARE without it: the same model, the same routing, only the
bytes the kernel reads differ. Also counts, per stack, how many discriminators each call scored from
the float32 panel. Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/diagnostics/screen_ab.py STAGES
"""

import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch

torch.set_num_threads(1)
import routing_overhead as ro

from clare.continual import native

stages = int(sys.argv[1])
repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 150
model, plain = ro.synthetic_policy(stages, with_plain=True)
obs = ro.Observations(model.base, 1)
model.predict_action_chunk(obs.next(), seed=0)  # builds every stack's constants and kernel
stacks = ro.stacks_with_kernels()
pairs = []
for stack in stacks:  # each stack's kernel as prepared, and one prepared without a screen
    k = stack._cache
    saved, native.SCREEN_MIN_BYTES = native.SCREEN_MIN_BYTES, 1 << 62
    pairs.append((k, k.kernel, stack._kernel(k)))
    native.SCREEN_MIN_BYTES = saved
exact: dict[int, list[int]] = {}
original = native.Prepared.__call__


def counting(self, x, ends, cached=True):
    scored = original(self, x, ends, cached)
    if self.screen is not None:
        exact.setdefault(self.head[1], []).append(scored.exact)
    return scored


def use(which: int):
    def run():
        for k, *kernels in pairs:
            k.kernel = kernels[which]
        return model.predict_action_chunk(obs.next(), seed=0)

    return run


native.Prepared.__call__ = counting
runs = [lambda: plain.predict_action_chunk(obs.next(), seed=0), use(0), use(1)]
t = ro.paired_times(runs, repeats)
names = ["base", "clare, float16 screen", "clare, float32 panel"]
for n, x in zip(names, t, strict=True):
    print(f"{n}: median {x.cpu_median * 1e3:.2f} ms, fastest {x.cpu * 1e3:.2f}")
screen, float32 = (x.cpu_median / t[0].cpu_median for x in t[1:])
print(f"ratio of medians: screen {screen:.3f}, float32 {float32:.3f}")
for count, values in sorted(exact.items()):
    middle = statistics.median(values)
    print(f"stack of {count}: scored from float32 per call, median {middle}, max {max(values)}")
