#!/usr/bin/env bash
# The whole twins benchmark in two lanes, one per core: every method with seeds 0, 1 and 2, seed 0 of
# every method first (CLARE's and ER's in different lanes, so they resume side by side). The per-task
# reference of seed 0 goes first: its loss curves
# (summarize_reference.py) show whether STEPS lets a task's loss flatten, before the other methods
# have spent their hours. Lane 2 first finishes the paired CW10 ER run (issue 24's CW10 check).
# Each entry is BENCH/SEED:METHOD, run as docs/results/BENCH/run.sh SEED METHOD: a finished run is
# skipped and an interrupted one continues after its last finished stage, so rerunning this script
# picks up where it stopped (never run it twice at once). Usage, from the repository root after
# `make venv` and the twins base (make_base.sh, committed in base/; sitting.sh runs both in order):
#   bash docs/results/twins/queue.sh
set -uo pipefail
lane() {
  for entry in "$@"; do
    bench=${entry%%/*}
    run=${entry#*/}
    log="docs/results/$bench/logs/${run/:/_}.log"
    mkdir -p "docs/results/$bench/logs"
    bash "docs/results/$bench/run.sh" ${run/:/ } > "$log" 2>&1 || echo "$entry failed: see $log" >&2
  done
}
lane twins/0:per_task_ref twins/0:zero_shot twins/0:clare twins/1:zero_shot twins/1:clare \
  twins/1:er twins/1:per_task_ref twins/2:zero_shot twins/2:clare twins/2:er twins/2:per_task_ref &
lane cw10_paired/0:er twins/0:er_1 twins/0:seqfft twins/0:er twins/1:er_1 twins/1:seqfft twins/2:er_1 twins/2:seqfft &
wait
