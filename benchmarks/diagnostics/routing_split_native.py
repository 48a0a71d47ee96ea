# ruff: noqa: E402
"""Where CLARE's batch-1 overhead goes with the native kernel: the adapters, the glue, the kernel.

Times in rotating turns (``routing_overhead.paired_times``) on the benchmark's random states: the plain
base; CLARE with one stage's adapters forced (no discriminator runs); CLARE with every kernel call
answered from a recording of the same call (routing's Python glue without the kernel's reads); and
CLARE as it runs. (``routing_split.py`` replays ``scores``, which the kernel path no longer calls.)
Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/diagnostics/routing_split_native.py STAGES
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch

torch.set_num_threads(1)
import routing_overhead as ro

from clare.continual import native

stages = int(sys.argv[1])
model, plain = ro.synthetic_policy(stages, with_plain=True)
base = model.base
links = model.stage_links(stages)
obs = ro.Observations(base, 1)
orig = native.Prepared.__call__
rec = {}


def recording(self, x, ends, cached=True):
    out = orig(self, x, ends, cached)
    rec[(id(self), obs.turn)] = out
    return out


def replay(self, x, ends, cached=True):
    return rec[(id(self), obs.turn)]


native.Prepared.__call__ = recording
for _ in range(len(obs.batches) * 2):
    model.predict_action_chunk(obs.next(), seed=0)


def glue():
    native.Prepared.__call__ = replay
    try:
        return model.predict_action_chunk(obs.next(), seed=0)
    finally:
        native.Prepared.__call__ = orig


runs = [
    lambda: plain.predict_action_chunk(obs.next(), seed=0),
    lambda: ro.forced_chunk(model, links, obs.next()),
    glue,
    lambda: model.predict_action_chunk(obs.next(), seed=0),
]
t = ro.paired_times(runs, 150)
names = ["base", "forced", "glue (kernel replayed)", "clare"]
for n, x in zip(names, t, strict=True):
    print(f"{n}: median {x.cpu_median * 1e3:.2f} ms, fastest {x.cpu * 1e3:.2f}")
