#!/usr/bin/env bash
# The check before the twins sequence was fixed (issue 24): the per-task reference (the twins base
# fine-tuned afresh on each task alone, 2000 steps, loss curve every 50 steps) on every candidate twin
# (clare.sim.tasks.TWINS_CANDIDATES) with the goal hidden, 50 rollouts each, episodes capped at 300 steps.
# It says which pairs are solvable without the goal, and whether 2000 steps flatten the loss.
# Usage, from the repository root after `make venv` and with the base in docs/results/twins/base:
#   bash docs/results/twins/check/run.sh
set -euo pipefail
OUT=docs/results/twins/check/per_task_ref_seed0.json
if [ -f "$OUT" ]; then echo "$OUT exists: this run is complete"; exit 0; fi
OMP_NUM_THREADS=1 .venv/bin/clare bench run --method per_task_ref --sequence twins-candidates --obs state \
  --goal hidden --config small --steps 2000 --rollouts 50 --seed 0 --episodes 20 \
  --base docs/results/twins/base --max-steps 300 --out "$OUT"
