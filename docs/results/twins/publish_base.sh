#!/usr/bin/env bash
# Publish the finished twins base (make_base.sh's OUT, default .clare/base-twins) where the benchmark
# reads it: its policy (model.safetensors, config.json) in docs/results/twins/base/ with SHA256SUMS,
# its loss curve beside it as docs/results/twins/base_loss_curve.json, committed; the unfinished
# pre-training's checkpoint (base.state/, save_base.sh) is then removed from the tree.
# Usage, from the repository root: bash docs/results/twins/publish_base.sh [OUT]
set -euo pipefail
OUT=${1:-.clare/base-twins}
DEST=docs/results/twins/base
for name in model.safetensors config.json loss_curve.json; do
  [ -f "$OUT/$name" ] || { echo "$OUT/$name is missing: the pre-training has not finished" >&2; exit 1; }
done
mkdir -p "$DEST"
cp "$OUT/model.safetensors" "$OUT/config.json" "$DEST/"
(cd "$DEST" && sha256sum model.safetensors config.json > SHA256SUMS)
cp "$OUT/loss_curve.json" docs/results/twins/base_loss_curve.json
paths=("$DEST" docs/results/twins/base_loss_curve.json)
if [ -d docs/results/twins/base.state ]; then git rm -rq docs/results/twins/base.state; paths+=(docs/results/twins/base.state); fi
git add -f -- "$DEST" docs/results/twins/base_loss_curve.json
git commit -q -m "results: the twins base, pre-trained by docs/results/twins/make_base.sh at $(git rev-parse --short HEAD)" -- "${paths[@]}"
git log --oneline -1
