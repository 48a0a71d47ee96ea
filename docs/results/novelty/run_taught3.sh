#!/usr/bin/env bash
# Issue 25's novelty check: a policy taught 3 tasks (CW10's first three: hammer, push-wall,
# faucet-close) from the shipped base (assets/base-tiny-state) with the default stage settings
# (ClareConfig preset `small`: 2,000 adapter and 2,000 discriminator steps), then scored on fresh
# scripted frames of demonstration seed 900 (the model learned from seed 0; the novelty threshold and
# the way frames and instruction combine were chosen on seed 901, the instruction distance on other
# tasks' instructions: calibrate_instruction_distance.py): seen tasks, never-taught tasks, reworded
# instructions and never-taught instructions on the taught tasks' frames.
# Usage, from the repository root after `make venv`: bash docs/results/novelty/run_taught3.sh
set -euo pipefail
RUN=docs/results/novelty/taught3_tiny_seed0.json
[ -f "$RUN" ] || OMP_NUM_THREADS=1 .venv/bin/clare bench run --method clare \
  --sequence hammer,push-wall,faucet-close --obs state --config small --steps 2000 --rollouts 10 \
  --seed 0 --episodes 20 --base assets/base-tiny-state --max-steps 300 --keep-state --out "$RUN"
for seed in 901 900; do  # the calibration frames, then the measured ones
  OMP_NUM_THREADS=1 .venv/bin/clare bench novelty --state docs/results/novelty/taught3_tiny_seed0.state \
    --seed "$seed" --out "docs/results/novelty/novelty_taught3_tiny_seed$seed.json"
done
