#!/usr/bin/env bash
# The layer-placement ablation of issue 12 on the first five CW10 tasks: every row trains 2000 steps per
# stage on the strong base, seed 0, 30 rollouts per task and stage. Usage, from the repository root:
#   bash docs/results/ablation_cw5/run.sh ROW [BASE]
# SEED=1 bash ... runs another seed of a row into ROW_seed1.json (the report averages a row's seeds).
# ROW: cond (the conditioning projection only, a 128-wide adapter), projections (per-feature projections
# and the conditioning projection), projections_adaln (those and every AdaLN modulation),
# projections_narrow (the projections sized to 3% of the base: a 96-wide conditioning adapter, a
# 64-wide state one, a 4-wide text one, whose input is one instruction per stage, and a small text
# discriminator; the default since this ablation), projections_adaln_narrow (projections and AdaLN
# sized to 3% of the base: 8-wide AdaLN adapters with small discriminators, 32-wide projection
# adapters), instructed_adaln_narrow (projections_adaln_narrow without the state's projection: only
# the layers whose input carries the instruction, docs/results/README.md, the twins section). Every row names the sizes it
# changes from the dataclass defaults in full, so it means the same whatever the `small` preset is.
set -euo pipefail
ROW=$1
BASE=${2:-docs/results/base_small_state/policy}
SEED=${SEED:-0}
NAME=$ROW
[ "$SEED" != 0 ] && NAME=${ROW}_seed${SEED}
[ -f "docs/results/ablation_cw5/${NAME}.json" ] && { echo "row $NAME is complete"; exit 0; }
case "$ROW" in
  cond) CONFIG='{"layer_kind": "cond", "adapter_widths": {"proj_cond": 128}, "discriminator_hiddens": {}}' ;;
  projections) CONFIG='{"layer_kind": "projections", "adapter_widths": {"proj_cond": 128}, "discriminator_hiddens": {}}' ;;
  projections_adaln) CONFIG='{"layer_kind": "projections_adaln", "adapter_widths": {"proj_cond": 128}, "discriminator_hiddens": {}}' ;;
  projections_adaln_narrow) CONFIG='{"layer_kind": "projections_adaln", "adapter_widths": {"proj_cond": 32, "proj_state": 32, "proj_text": 4, "decoder": 8}, "discriminator_hiddens": {"proj_cond": [16, 4, 16], "proj_state": [16, 4, 16], "proj_text": [8, 2, 8], "decoder": [8, 2, 8]}}' ;;
  instructed_adaln_narrow) CONFIG='{"layer_kind": "instructed_adaln", "adapter_widths": {"proj_cond": 32, "proj_text": 4, "decoder": 8}, "discriminator_hiddens": {"proj_cond": [16, 4, 16], "proj_text": [8, 2, 8], "decoder": [8, 2, 8]}}' ;;
  projections_narrow) CONFIG='{"layer_kind": "projections", "adapter_widths": {"proj_cond": 96, "proj_state": 64, "proj_text": 4}, "discriminator_hiddens": {"proj_text": [8, 2, 8]}}' ;;
  *) echo "unknown row $ROW" >&2; exit 2 ;;
esac
OMP_NUM_THREADS=1 .venv/bin/clare bench run --method clare --sequence cw10 --stages 5 --obs state --config small \
  --steps 2000 --rollouts 30 --seed "$SEED" --episodes 20 --base "$BASE" --max-steps 300 \
  --clare-config "$CONFIG" --keep-state --out "docs/results/ablation_cw5/${NAME}.json"
