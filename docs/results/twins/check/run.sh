#!/usr/bin/env bash
# The check before the twins sequence was fixed (issue 24): the per-task reference (the twins base
# fine-tuned afresh on each task alone, 2000 steps, loss curve every 50 steps) on every candidate twin
# (clare.sim.tasks.TWINS_CANDIDATES) with the goal hidden, 50 rollouts each, episodes capped at 300 steps.
# It says which pairs are solvable without the goal, and whether 2000 steps flatten the loss. The ten
# candidates run as two halves, one per core (PART a or b).
# Usage, from the repository root after `make venv` and with the base in docs/results/twins/base:
#   bash docs/results/twins/check/run.sh a & bash docs/results/twins/check/run.sh b
set -euo pipefail
PART=$1
case "$PART" in
  a) TASKS=faucet-open,faucet-close,window-open,window-close,drawer-open ;;
  b) TASKS=drawer-close,door-lock,door-unlock,handle-press,handle-pull ;;
  *) echo "PART must be a or b" >&2; exit 2 ;;
esac
OUT=docs/results/twins/check/per_task_ref_${PART}_seed0.json
if [ -f "$OUT" ]; then echo "$OUT exists: this run is complete"; exit 0; fi
OMP_NUM_THREADS=1 .venv/bin/clare bench run --method per_task_ref --sequence "$TASKS" --obs state \
  --goal hidden --config small --steps 2000 --rollouts 50 --seed 0 --episodes 20 \
  --base docs/results/twins/base --max-steps 300 --out "$OUT"
