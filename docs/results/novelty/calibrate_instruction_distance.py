"""Issue 25: the small preset's ``instruction_distance``, chosen on instructions the check does not use.

The novelty check (run_taught3.sh) teaches hammer, push-wall and faucet-close and scores their
rewordings and other tasks' instructions on their frames. This calibration reads only the other seven
CW10 tasks: in all-MiniLM-L6-v2's space (unit vectors, the text projection's input), the distance of
each of their rewordings (``REWORDINGS``) to its own instruction, and of every other Meta-World task's
instruction to it. The distance chosen is the largest on a 0.01 grid at which at least 90% of the other
tasks' instructions lie at or beyond it (flagged), so rewordings are flagged as rarely as that allows.
Usage, from the repository root: .venv/bin/python docs/results/novelty/calibrate_instruction_distance.py
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from clare.policy.text import MiniLMTextEncoder
from clare.sim.tasks import CW10, REWORDINGS, TASKS

CHECKED = ("hammer", "push-wall", "faucet-close")  # what run_taught3.sh teaches and measures
FLAGGED = 0.9  # the share of other tasks' instructions the distance must flag
OUT = "docs/results/novelty/instruction_distance_calibration.json"


def main() -> None:
    encoder = MiniLMTextEncoder()
    names = sorted(TASKS)
    own = encoder.encode([TASKS[n].instruction for n in names]).double()
    held_out = [t for t in CW10 if t not in CHECKED]
    rewordings, others = {}, {}
    for task in held_out:
        i = names.index(task)
        texts = list(REWORDINGS[task])
        rewordings[task] = (encoder.encode(texts).double() - own[i]).norm(dim=1).tolist()
        others[task] = [float((own[j] - own[i]).norm()) for j in range(len(names)) if j != i]
    reworded = np.concatenate([rewordings[t] for t in held_out])
    other = np.concatenate([others[t] for t in held_out])
    grid = np.round(np.arange(0.01, 2.0, 0.01), 2)
    chosen = float(max(d for d in grid if np.mean(other >= d) >= FLAGGED))
    result = {
        "commit": subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip(),
        "encoder": "all-MiniLM-L6-v2",
        "held_out_tasks": held_out,
        "rule": f"the largest distance (0.01 grid) flagging at least {FLAGGED:.0%} of other instructions",
        "instruction_distance": chosen,
        "rewordings_flagged": float(np.mean(reworded >= chosen)),
        "other_instructions_flagged": float(np.mean(other >= chosen)),
        "rewording_distance": {"max": float(reworded.max()), "median": float(np.median(reworded))},
        "other_distance_quantiles": {
            q: float(np.quantile(other, float(q))) for q in ("0.01", "0.05", "0.1", "0.5")
        },
        "rewordings": rewordings,
    }
    with open(OUT, "w") as f:
        json.dump(result, f, indent=2)
    json.dump({k: v for k, v in result.items() if k != "rewordings"}, sys.stdout, indent=2)


if __name__ == "__main__":
    main()
