"""Plot a pre-training run's loss_curve.json (written by clare pretrain) as loss_curve.png beside it.

.venv/bin/python docs/results/base_small_state/plot_curve.py RUN_DIR/loss_curve.json OUT.png
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(source: str, out: str) -> None:
    data = json.loads(Path(source).read_text())
    steps, losses = zip(*data["points"], strict=True)
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(steps, losses, linewidth=1)
    ax.set_yscale("log")
    ax.set_xlabel("optimisation step")
    ax.set_ylabel(f"flow-matching loss (mean of {data['every']} steps)")
    ax.set_title(f"pre-training, batch {data['batch_size']}")
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(out, dpi=120)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
