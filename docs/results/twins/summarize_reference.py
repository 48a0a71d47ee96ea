"""Summarise the per-task reference on the twins sequence: per task, its success with the goal hidden,
its zero-shot success and its loss curve (how much the loss still fell over the last 500 steps, which
is how the number of steps per stage was checked), and draw the curves into loss_curves.png.

.venv/bin/python docs/results/twins/summarize_reference.py docs/results/twins/per_task_ref_seed0.json \
    > docs/results/twins/reference_summary.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def flatness(curve: list[float], every: int, window: int = 500) -> float:
    """Relative fall of the mean loss over the last ``window`` steps against the ``window`` before."""
    k = max(1, window // every)
    last, before = np.mean(curve[-k:]), np.mean(curve[-2 * k : -k])
    return float((before - last) / before)


def main(paths: list[str]) -> dict:
    rows: dict[str, dict] = {}
    fig, ax = plt.subplots(figsize=(7, 4))
    for path in paths:
        run = json.loads(Path(path).read_text())
        for n, (task, stage) in enumerate(zip(run["tasks"], run["stages"], strict=True)):
            curve, every = stage["loss_curve"], stage["loss_curve_every"]
            rows[task] = {
                "success": run["matrix"][n][n],
                "zero_shot": run["zero_shot"][task],
                "final_loss": stage["loss"],
                "fall_over_last_500_steps": flatness(curve, every),
                "source": Path(path).name,
            }
            ax.plot(np.arange(1, len(curve) + 1) * every, curve, linewidth=1, label=task)
    ax.set_yscale("log")
    ax.set_xlabel("optimisation step")
    ax.set_ylabel("flow-matching loss (mean of 50 steps)")
    ax.set_title("per-task reference on the twins base, goal hidden")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(Path(paths[0]).parent / "loss_curves.png", dpi=120)
    return rows


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1:]), indent=2))
