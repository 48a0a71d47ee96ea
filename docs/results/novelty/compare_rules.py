"""Issue 25: how three ways of combining the frames' and the instruction's evidence flag each set of
``clare bench novelty`` (seen, never-taught, new instruction, reworded), on one taught model.

Per frame it computes the frames' z over every varying layer (``f``), over the state projection alone
(``s``) and the instruction's z (``w``, distance 0.87, novelty_z 2.5), then the share at or above 2.5
under: the sum over all varying layers (the rule before ``d25ba2b``), the larger of all varying layers
and the instruction, and the larger of the observation-only layer and the instruction (the rule since).
The README's comparison is this on seed 901 (the calibration frames) of the model run_taught3.sh keeps.
Usage, from the repository root after run_taught3.sh:
  OMP_NUM_THREADS=1 .venv/bin/python docs/results/novelty/compare_rules.py 901
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from clare.bench.novelty import default_unseen, load_run_model
from clare.continual.routing import frames_z, instruction_z
from clare.data.frames import ActionChunkFrames
from clare.sim.demos import generate_demos
from clare.sim.tasks import REWORDINGS, ObsConfig, get_task

STATE = Path("docs/results/novelty/taught3_tiny_seed0.state")
LEARNED = ["hammer", "push-wall", "faucet-close"]
NOVELTY_Z, DISTANCE = 2.5, 0.87


def evidence(model, task: str, text: str, seed: int) -> np.ndarray:
    """(N, 3): f, s and w per frame of 5 fresh episodes of ``task`` under instruction ``text``."""
    frames = ActionChunkFrames(
        generate_demos(task, 5, ObsConfig(), seed=seed, progress=False), model.base.config.chunk_size
    )
    out = []
    for start in range(0, len(frames), 256):
        part = frames.batch(np.arange(start, min(len(frames), start + 256)))
        part["task"] = [text] * len(part["task"])
        with torch.no_grad():
            _, report = model.predict_with_routing(part, seed=0, num_inference_steps=1)
        every = list(report.layers.values())
        for decision in every:
            decision.observation_only = False  # f: every varying layer, as before d25ba2b
        state = [report.layers["proj_state"]]
        words = instruction_z(every, NOVELTY_Z, DISTANCE)
        out.append(np.stack([frames_z(every).numpy(), frames_z(state).numpy(), words.numpy()], 1))
    return np.concatenate(out)


def main() -> None:
    seed = int(sys.argv[1])
    model, _ = load_run_model(STATE)
    unseen = default_unseen(LEARNED)
    sets = {
        "seen": [evidence(model, t, get_task(t).instruction, seed) for t in LEARNED],
        "unseen": [evidence(model, t, get_task(t).instruction, seed) for t in unseen],
        "new_instruction": [
            evidence(model, t, get_task(unseen[i % len(unseen)]).instruction, seed)
            for i, t in enumerate(LEARNED)
        ],
        "reworded": [evidence(model, t, r, seed) for t in LEARNED for r in REWORDINGS[t]],
    }
    rules = {
        "sum_of_all_varying_and_instruction": lambda f, s, w: np.where(
            (f > 0) | (w > 0), np.clip(f, 0, None) + np.clip(w, 0, None), f
        ),
        "max_of_all_varying_and_instruction": lambda f, s, w: np.maximum(f, w),
        "max_of_observation_only_and_instruction": lambda f, s, w: np.maximum(s, w),
    }
    result = {
        name: {k: float(np.mean(rule(*np.concatenate(v).T) >= NOVELTY_Z)) for k, v in sets.items()}
        for name, rule in rules.items()
    }
    print(json.dumps({"seed": seed, "flagged": result}, indent=1))


if __name__ == "__main__":
    main()
