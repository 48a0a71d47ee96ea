#!/usr/bin/env bash
# CW10 again with paired evaluation (issue 24): the settings of docs/results/cw10_strong (the strong base,
# 2000 steps a stage, 30 rollouts per cell, episodes capped at 300 steps, goal visible), now with every
# episode's environment and noise fixed by (seed, task, episode, chunk) and a stage-0 zero-shot row.
# Usage, from the repository root after `make venv`: bash docs/results/cw10_paired/run.sh SEED METHOD
# Rerunning an interrupted command continues after its last finished stage (METHOD_seedSEED.state/).
set -euo pipefail
SEED=$1
METHOD=$2
OUT=docs/results/cw10_paired/${METHOD}_seed${SEED}.json
if [ -f "$OUT" ]; then echo "$OUT exists: this run is complete"; exit 0; fi
# One process per run: a second start of the same run (another lane, a second queue) leaves it alone.
exec 9> "${OUT%.json}.lock"
flock -n 9 || { echo "$OUT: this run is going on in another process"; exit 0; }
OMP_NUM_THREADS=1 .venv/bin/clare bench run --method "$METHOD" --sequence cw10 --obs state --config small \
  --steps 2000 --rollouts 30 --seed "$SEED" --episodes 20 --base docs/results/base_small_state/policy \
  --max-steps 300 --out "$OUT"
