# ruff: noqa: E402
"""What the float16 screen adds to a loaded policy's memory (issue 29): the benchmark's synthetic
model with STAGES stages, its resident memory after a first act with the screen, and the bytes of the
screens it holds beside those of the float32 panels.
Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/diagnostics/screen_memory.py STAGES
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch

torch.set_num_threads(1)
import routing_overhead as ro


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
