#!/usr/bin/env bash
# Is handle-pull's 0% (CLARE seeds 0 and 1 of the twins run) the expansion rule's doing? In both seeds,
# at handle-pull's stage every AdaLN layer's z-score against drawer-close's discriminator was below
# gamma = 2.5, so Alg. 1 linked those layers to drawer-close's adapters. Here drawer-close, then
# handle-pull, with the twins settings (goal hidden, twins base, 2,000 steps, 20 demonstrations,
# 50 rollouts, 300-step episodes, seed 1): CLARE's default against the same with gamma = 0, which
# expands every layer (handle-pull then trains AdaLN adapters of its own). The two runs share stage 1
# exactly (gamma only decides from stage 2 on). One after the other, beside the twins queue. Usage,
# from the repository root: bash docs/results/twins/handle_pull_pair/run.sh
set -euo pipefail
OUT=docs/results/twins/handle_pull_pair
COMMON=(--sequence drawer-close,handle-pull --obs state --goal hidden --config small --steps 2000 --rollouts 50
  --seed 1 --episodes 20 --base docs/results/twins/base --max-steps 300)
OMP_NUM_THREADS=1 .venv/bin/clare bench run --method clare "${COMMON[@]}" --out $OUT/default.json
OMP_NUM_THREADS=1 .venv/bin/clare bench run --method clare "${COMMON[@]}" --clare-config '{"gamma": 0}' \
  --out $OUT/gamma0.json
