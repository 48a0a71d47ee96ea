#!/usr/bin/env bash
# One run of the CW10 benchmark in the regime of issue 13: the strong base (docs/results/base_small_state),
# 2000 optimisation steps per stage for every method, 30 rollouts per task and stage, episodes capped at
# 300 steps. Usage, from the repository root after `make venv`:
#   bash docs/results/cw10_strong/run.sh SEED METHOD [BASE]
# METHOD: clare, er, er_bounded, seqfft, per_task_ft (or seqlora, packnet, ewc). BASE defaults to
# docs/results/base_small_state/policy (the committed base; make_base.sh makes it again). Rerunning an interrupted
# command continues after its last finished stage (METHOD_seedSEED.state/ holds what it learned).
set -euo pipefail
SEED=$1
METHOD=$2
BASE=${3:-docs/results/base_small_state/policy}
OUT=docs/results/cw10_strong/${METHOD}_seed${SEED}.json
if [ -f "$OUT" ]; then echo "$OUT exists: this run is complete"; exit 0; fi
EXTRA=()
[ "$METHOD" = clare ] && EXTRA+=(--keep-state)
OMP_NUM_THREADS=1 .venv/bin/clare bench run --method "$METHOD" --sequence cw10 --obs state --config small \
  --steps 2000 --rollouts 30 --seed "$SEED" --episodes 20 --base "$BASE" --max-steps 300 \
  --out "$OUT" "${EXTRA[@]}"
