#!/usr/bin/env bash
# The faucet twins alone (faucet-open, then faucet-close), goal hidden, on the twins base, with the
# twins settings (2,000 steps, 20 demonstrations, 300-step episodes) but 30 rollouts: CLARE with the
# placement of the first twins run (projections_adaln: the state's projection too) against the same
# without the state's projection (the instructed projections and AdaLN, given here as target_modules,
# which is what the instructed_adaln placement names). Ran at f0a3634. Usage, from the repository root:
#   bash docs/results/twins/faucet_pair/run.sh
set -euo pipefail
OUT=docs/results/twins/faucet_pair
COMMON=(--sequence faucet-open,faucet-close --obs state --goal hidden --config small --steps 2000 --rollouts 30
  --seed 0 --episodes 20 --base docs/results/twins/base --max-steps 300)
OMP_NUM_THREADS=1 .venv/bin/clare bench run --method clare "${COMMON[@]}" --out $OUT/projections_adaln.json &
OMP_NUM_THREADS=1 .venv/bin/clare bench run --method clare "${COMMON[@]}" \
  --clare-config '{"target_modules": ["proj_text", "proj_cond", "decoder\\.blocks\\.\\d+\\.adaln"]}' \
  --out $OUT/instructed_adaln.json &
wait
