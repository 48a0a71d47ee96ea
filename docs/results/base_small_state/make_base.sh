#!/usr/bin/env bash
# The strong CW10 base (issue 13): a `small` state policy pre-trained on the 38 Meta-World v3 tasks
# outside CW10 whose scripted experts succeed reliably (clare.sim.tasks.PRETRAIN_ALL), 20 scripted
# demonstrations each. Run from the repository root after `make venv`; OUT defaults to .clare/base-small-state.
# Rerunning the same command resumes an interrupted pre-training from its last checkpoint.
# Its result is committed in policy/ (model.safetensors and config.json, checksums in policy/SHA256SUMS;
# made at commit 88254f3 in 85 minutes on one core), so the benchmarks need not pay for it again.
set -euo pipefail
OUT=${1:-.clare/base-small-state}
DEMOS=${DEMOS:-$OUT-demos}
TASKS=$(.venv/bin/python -c "from clare.sim.tasks import PRETRAIN_ALL; print(' '.join(PRETRAIN_ALL))")
for task in $TASKS; do
  [ -f "$DEMOS/$task/meta/info.json" ] || \
    OMP_NUM_THREADS=1 .venv/bin/clare bench demos --task "$task" --episodes 20 --seed 0 --out "$DEMOS/$task"
done
OMP_NUM_THREADS=1 .venv/bin/clare pretrain $(for task in $TASKS; do echo --data "$DEMOS/$task"; done) \
  --out "$OUT" --config small --obs state --steps 20000 --batch-size 64 --lr 3e-4 --seed 0 \
  --checkpoint-every 1000 --threads 1
