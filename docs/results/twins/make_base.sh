#!/usr/bin/env bash
# The twins base (issue 24): a `small` state policy pre-trained with the goal hidden on the reliable
# Meta-World v3 tasks that are neither member of any same-scene twin pair (clare.sim.tasks.PRETRAIN_TWINS,
# 21 tasks), 20 scripted demonstrations each, with the recipe of the CW10 base (base_small_state): 20,000
# steps at batch 64, lr 3e-4. Run from the repository root after `make venv`; OUT defaults to
# .clare/base-twins. Rerunning the same command resumes an interrupted pre-training from its last
# checkpoint. Its last step (publish_base.sh) commits the result in base/ (model.safetensors,
# config.json, SHA256SUMS) beside base_loss_curve.json, so the benchmark need not pay for it again.
# An unfinished pre-training continues on another machine from base.state/ (the newest checkpoint,
# committed by save_base.sh before a sitting ends): it is restored into OUT when OUT has none.
set -euo pipefail
OUT=${1:-.clare/base-twins}
DEMOS=${DEMOS:-$OUT-demos}
SAVED=docs/results/twins/base.state
if [ ! -f "$OUT/checkpoints/last/training_state.pt" ] && [ -f "$SAVED/training_state.pt" ]; then
  mkdir -p "$OUT/checkpoints"
  cp -r "$SAVED" "$OUT/checkpoints/last"
  echo "resuming the pre-training from $SAVED (step $(.venv/bin/python -c "import json,sys; print(json.load(open(sys.argv[1]))['step'])" "$SAVED/progress.json"))"
fi
TASKS=$(.venv/bin/python -c "from clare.sim.tasks import PRETRAIN_TWINS; print(' '.join(PRETRAIN_TWINS))")
for task in $TASKS; do
  [ -f "$DEMOS/$task/meta/info.json" ] || \
    OMP_NUM_THREADS=1 .venv/bin/clare bench demos --task "$task" --episodes 20 --seed 0 --goal hidden \
      --out "$DEMOS/$task"
done
OMP_NUM_THREADS=1 .venv/bin/clare pretrain $(for task in $TASKS; do echo --data "$DEMOS/$task"; done) \
  --out "$OUT" --config small --obs state --steps 20000 --batch-size 64 --lr 3e-4 --seed 0 \
  --checkpoint-every 1000 --threads 1
bash docs/results/twins/publish_base.sh "$OUT"
