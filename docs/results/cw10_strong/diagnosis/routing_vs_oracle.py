"""Diagnosis of CLARE's drops on CW10: the final model of a `--keep-state` run, evaluated on the tasks
it lost ground on with its own routing and with oracle routing (each observation routed by the stage
that learned its instruction), on the benchmark's evaluation seeds, with per-task routing accuracy.
The committed figures came from the unpaired evaluation of 98071a0; today the script evaluates paired.

Usage, from the repository root: .venv/bin/python docs/results/cw10_strong/diagnosis/routing_vs_oracle.py
    docs/results/cw10_strong/clare_seed0.state TASK [TASK ...] > docs/results/cw10_strong/diagnosis/X.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from clare.baselines.clare_method import OracleChunks, RoutedChunks
from clare.bench.novelty import load_run_model
from clare.sim.rollout import Evaluator
from clare.sim.tasks import ObsConfig, get_task


def main(state: Path, tasks: list[str]) -> dict:
    torch.set_num_threads(1)
    model, run = load_run_model(state)
    learned = run["tasks"][: run["stages_done"]]
    stage_of = {get_task(task).instruction: stage for stage, task in enumerate(learned, 1)}
    out: dict = {"state": str(state), "stages": run["stages_done"], "rollouts": run["rollouts"], "tasks": {}}
    with Evaluator(ObsConfig(mode=run["obs"]), max_steps=run["max_steps"]) as evaluator:
        for task in tasks:
            routed = RoutedChunks(model, stage_of)
            own = evaluator.evaluate(routed, [task], n_rollouts=run["rollouts"], progress=False)[task]
            oracle = evaluator.evaluate(
                OracleChunks(model, stage_of), [task], n_rollouts=run["rollouts"], progress=False
            )[task]
            out["tasks"][task] = {
                "success_routed": own.success_rate,
                "success_oracle": oracle.success_rate,
                "routing_accuracy": routed.correct / max(routed.total, 1),
                "routing_accuracy_per_layer": {
                    name: count / max(routed.total, 1) for name, count in routed.layer_correct.items()
                },
            }
            print(task, json.dumps(out["tasks"][task]), file=sys.stderr)
    return out


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]), sys.argv[2:]), indent=2))
