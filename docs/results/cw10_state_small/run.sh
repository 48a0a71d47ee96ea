#!/usr/bin/env bash
# One run of the CPU benchmark committed beside this script (all runs share these settings).
# Usage, from the repository root: bash docs/results/cw10_state_small/run.sh SEED METHOD
set -euo pipefail
seed="$1"
method="$2"
OMP_NUM_THREADS=1 .venv/bin/clare bench run --method "$method" --sequence cw10 --obs state --config small \
  --steps 500 --rollouts 20 --seed "$seed" --episodes 20 \
  --pretrain-steps 2000 --pretrain-episodes 10 --max-steps 300 \
  --out "docs/results/cw10_state_small/${method}_seed${seed}.json"
