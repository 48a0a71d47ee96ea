# ruff: noqa: E402, B023, E501
"""Routing cost per expandable layer at 40 synthetic stages (ClareLayer.decide timed alone, batch 1), and a profile of one layer: docs/results/routing_overhead.md.

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/diagnostics/routing_per_layer.py
"""

import sys

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]
import torch

torch.set_num_threads(1)
import routing_overhead as ro
from policy_inference import median_seconds

from clare.continual import ClareConfig, ClarePolicy

base = ro.make_base("small", 0)
model = ClarePolicy(base, ClareConfig.preset("small")).eval()
ro.synthesize_stages(model, 40, seed=40)
batch = ro.make_batch(base, 1, 0)


def med(fn, n=2000):
    return median_seconds(fn, n, warmup=50) * 1e6


with torch.inference_mode():
    tot = 0
    for layer in model.expandable():
        st = layer.stacked()
        D = st.weights[0].shape[1]
        x = torch.randn(1, D)
        e = med(lambda: st.errors(x))
        d = med(lambda: layer.decide(x))
        tot += d
        print(layer.name, "D", D, "J", st.error_mean.shape[0], f"errors {e:.0f} us, decide {d:.0f} us")
    print("total decide", tot)
    print("predict ms", med(lambda: model.predict_action_chunk(batch, seed=0), 50) / 1e3)
import cProfile
import pstats

layer = model.expandable()[1]
st = layer.stacked()
x = torch.randn(1, st.weights[0].shape[1])
with torch.inference_mode():
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(3000):
        layer.decide(x)
    pr.disable()
pstats.Stats(pr).sort_stats("tottime").print_stats(18)
