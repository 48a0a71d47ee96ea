# ruff: noqa: E402
"""What the float16 screen adds to a loaded policy's memory (issue 29): the benchmark's synthetic
model with STAGES stages, its resident memory after a first act with the screen, and the bytes of the
screens it holds beside those of the float32 panels; then the CPU time to prepare every stack's
routing constants (what the first act after a load or a weight change pays), with and without it.
Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/diagnostics/screen_memory.py STAGES
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch

torch.set_num_threads(1)
import routing_overhead as ro

from clare.continual import native


def resident_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


stages = int(sys.argv[1])
model, _ = ro.synthetic_policy(stages)
obs = ro.Observations(model.base, 1)
before = resident_mb()
model.predict_action_chunk(obs.next(), seed=0)
after = resident_mb()
kernels = [stack._cache.kernel for stack in ro.stacks_with_kernels()]
panels = sum(k.keep[0].numel() * 4 for k in kernels)
screens = sum(k.screen.half.numel() * 2 for k in kernels if k.screen is not None)
print(f"{stages} stages: RSS {before:.0f} MB before the first act, {after:.0f} MB after it")
print(f"float32 panels {panels / 1e6:.1f} MB in {len(kernels)} kernels; screens {screens / 1e6:.1f} MB")
print(f"screens per stage: {screens / stages / 1e3:.1f} KB")
for flag, name in ((native.SCREEN_MIN_BYTES, "with the screen"), (1 << 62, "without")):
    saved, native.SCREEN_MIN_BYTES = native.SCREEN_MIN_BYTES, flag
    began = time.process_time()
    for stack in ro.stacks_with_kernels():
        stack._cache = None
        stack._constants()
    print(f"routing constants of every stack, {name}: {(time.process_time() - began) * 1e3:.0f} ms")
    native.SCREEN_MIN_BYTES = saved
