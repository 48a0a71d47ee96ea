#!/usr/bin/env bash
# Commit the twins base's newest complete pre-training checkpoint (weights, optimiser, schedule and
# random state) as docs/results/twins/base.state/, so make_base.sh continues it exactly on another
# machine. Run from the repository root before a sitting ends, while or after make_base.sh runs.
# Usage: bash docs/results/twins/save_base.sh [OUT]   (OUT as given to make_base.sh, default .clare/base-twins)
set -euo pipefail
OUT=${1:-.clare/base-twins}
SAVED=docs/results/twins/base.state
last=""
for candidate in "$OUT/checkpoints/last" "$OUT/checkpoints/.old"; do
  if [ -f "$candidate/training_state.pt" ]; then last=$candidate; break; fi
done
if [ -z "$last" ]; then echo "no complete checkpoint under $OUT yet"; exit 0; fi
rm -rf "$SAVED.tmp"
cp -r "$last" "$SAVED.tmp"
step=$(.venv/bin/python -c "import sys, torch; print(torch.load(sys.argv[1], weights_only=False)['step'])" \
  "$SAVED.tmp/training_state.pt")
echo "{\"step\": $step}" > "$SAVED.tmp/progress.json"
rm -rf "$SAVED"
mv "$SAVED.tmp" "$SAVED"
git add -f -- "$SAVED"
git commit -q -m "results: the twins base's pre-training checkpoint at step $step, to continue elsewhere" -- "$SAVED"
git log --oneline -1
