#!/usr/bin/env bash
# The whole CW10 benchmark of issue 13 in two lanes, one per core, then its report and targets.
# Each run is `run.sh SEED METHOD`: a finished run is skipped and an interrupted one continues after
# its last finished stage, so rerunning this script after an interruption picks up where it stopped.
# Usage, from the repository root after `make venv`: bash docs/results/cw10_strong/queue.sh [BASE]
set -uo pipefail
DIR=docs/results/cw10_strong
mkdir -p "$DIR/logs"
lane() {
  for run in "$@"; do
    bash "$DIR/run.sh" ${run/:/ } "${BASE[@]}" > "$DIR/logs/${run/:/_}.log" 2>&1 \
      || echo "run ${run/:/ } failed: see $DIR/logs/${run/:/_}.log" >&2
  done
}
BASE=("$@")
lane 0:clare 0:er_bounded 0:seqfft 0:per_task_ft &
lane 1:clare 0:er 1:er_bounded 1:seqfft 1:er &
wait
.venv/bin/clare bench report "$DIR"/*_seed*.json --out "$DIR/report"
.venv/bin/python -m clare.bench.targets "$DIR"/*_seed*.json > "$DIR/report/targets.json"
