#!/usr/bin/env bash
# One run of the twins benchmark (issue 24): the twins sequence (clare.sim.tasks.TWINS, five same-scene pairs
# whose actions conflict) with the goal hidden, on the twins base (docs/results/twins/base, pre-trained
# on tasks outside every twin pair), STEPS optimisation steps a stage for every method, 50 rollouts per
# task and stage, episodes capped at 300 steps, paired evaluation.
# Usage, from the repository root after `make venv`: bash docs/results/twins/run.sh SEED METHOD
# METHOD: clare, er (half of each batch from all earlier data), er_1 (er_bounded with 1 demonstration
# per earlier task), seqfft, per_task_ref or zero_shot. Rerunning an interrupted command continues after
# its last finished stage (NAME_seedSEED.state/ holds what it learned; commit it to continue elsewhere).
set -euo pipefail
SEED=$1
METHOD=$2
STEPS=${STEPS:-2000}
EXTRA=()
NAME=$METHOD
if [ "$METHOD" = er_1 ]; then METHOD=er_bounded; NAME=er_bounded_1; EXTRA+=(--replay-episodes 1); fi
OUT=docs/results/twins/${NAME}_seed${SEED}.json
if [ -f "$OUT" ]; then echo "$OUT exists: this run is complete"; exit 0; fi
# One process per run: a second start of the same run (another lane, a second queue) leaves it alone.
exec 9> "${OUT%.json}.lock"
flock -n 9 || { echo "$OUT: this run is going on in another process"; exit 0; }
[ "$METHOD" = clare ] && EXTRA+=(--keep-state)
OMP_NUM_THREADS=1 .venv/bin/clare bench run --method "$METHOD" --sequence twins --obs state --goal hidden \
  --config small --steps "$STEPS" --rollouts 50 --seed "$SEED" --episodes 20 --base docs/results/twins/base \
  --max-steps 300 --out "$OUT" "${EXTRA[@]}"
