# ruff: noqa: E402
"""Issue 29's probe: how many discriminators a float16 copy of the panel would leave to score exactly.

On the routing benchmark's synthetic stages (the small default, 12 of its random states), per layer:
the gap between the two best errors (exact, float32), the largest change float16 panel weights make
to any error, the norm bound on that change (2 u16 (||W||_F ||h|| + ||b|| + ||x||)^2 in e^2, read in
e as the certificate reads the expansion's rounding, doubled), and how many discriminators that bound
leaves as candidates, which a screening step would then score in float32. Not code routing runs.
Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/diagnostics/fp16_screening.py [STAGES]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch

torch.set_num_threads(1)
from routing_overhead import Observations, make_base, synthesize_stages

from clare.continual import ClareConfig, ClarePolicy

stages = int(sys.argv[1]) if len(sys.argv) > 1 else 500
base = make_base("small", 0)
model = ClarePolicy(base, ClareConfig.preset("small"))
synthesize_stages(model, stages, seed=stages)
obs = Observations(base, 1)
u16 = 2.0**-11
stats = {}
for _ in range(12):
    with model.capturing() as captured:
        model.predict_action_chunk(obs.next(), seed=0)
    for layer in model.expandable():
        x = captured[layer.name][0].reshape(-1, captured[layer.name][0].shape[-1])[:1]
        stack = layer.stacked()
        exact = stack.errors(x)[:, 0]  # (J,)
        # fp16 panel: quantize first and last linears' weights and the last bias
        h1, hk = stack._widths
        panel16 = stack.panel.half().float()
        first = panel16[:, :, :h1].permute(1, 0, 2)  # (J, D, h1)
        h = torch.einsum("d,jdk->jk", x[0], first) + stack.first_bias
        if stack.relu[0]:
            h = h.relu()
        for (w, b), relu in zip(stack.middle, stack.relu[1:-1], strict=True):
            h = torch.einsum("jk,jok->jo", h, w) + b
            if relu:
                h = h.relu()
        last = panel16[:, :, h1 : h1 + hk].permute(1, 0, 2)  # (J, D, hk)
        bias = panel16[:, :, -1].t()
        rec = torch.einsum("jdk,jk->jd", last, h) + bias
        approx = (rec - x[0]).norm(dim=1)
        lastf = stack.panel[:, :, h1 : h1 + hk].permute(1, 0, 2)
        fh = lastf.flatten(1).norm(dim=1) * h.norm(dim=1)
        a16 = 2 * u16 * (fh + bias.norm(dim=1) + x.norm()) ** 2
        bound16 = 2 * torch.minimum(a16.sqrt(), a16 / approx.clamp_min(1e-12))
        best = approx.argmin()
        ceiling = (approx + bound16).min()
        candidates = int(((approx - bound16) <= ceiling).sum())
        sorted_e = exact.sort().values
        s = stats.setdefault(layer.name, [])
        s.append(
            (
                float(sorted_e[1] - sorted_e[0]),
                float((approx - exact).abs().max()),
                float(bound16[best]),
                candidates,
                len(exact),
                int(best == exact.argmin()),
            )
        )
for name, rows in stats.items():
    gaps = [r[0] for r in rows]
    d = [r[1] for r in rows]
    b = [r[2] for r in rows]
    c = [r[3] for r in rows]
    print(
        f"{name}: J={rows[0][4]} gap median {sorted(gaps)[len(gaps) // 2]:.4f} min {min(gaps):.4f}; "
        f"fp16 change max {max(d):.5f}; bound median {sorted(b)[len(b) // 2]:.4f}; candidates {c}; "
        f"same argmin {sum(r[5] for r in rows)}/{len(rows)}"
    )
