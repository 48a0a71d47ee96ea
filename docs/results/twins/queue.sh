#!/usr/bin/env bash
# The whole twins benchmark in two lanes, one per core: every method with seeds 0, 1 and 2. Both lanes
# walk one list, in order, and each takes the next run that is neither finished nor going on in the
# other lane (run.sh skips both at once: a finished run by its JSON, a running one by its lock), so the
# cores stay busy until the list is done and no core ever runs two. Seed 0 of every method comes first,
# then seed 1, then seed 2; within a seed CLARE and the replay methods go first, so a sitting that ends
# early leaves the comparison the issue asks for most nearly complete. The per-task reference of seed 0
# goes first of all: its loss curves (summarize_reference.py) show whether STEPS lets a task's loss
# flatten, before the other methods have spent their hours. The paired CW10 ER run is issue 24's CW10
# check. Each entry is BENCH/SEED:METHOD, run as docs/results/BENCH/run.sh SEED METHOD; an interrupted
# run continues after its last finished stage, so rerunning this script picks up where it stopped (never
# run it twice at once). Usage, from the repository root after `make venv` and the twins base
# (make_base.sh, committed in base/; sitting.sh runs both in order):
#   bash docs/results/twins/queue.sh
set -uo pipefail
RUNS=(
  twins/0:per_task_ref cw10_paired/0:er twins/0:zero_shot twins/0:clare twins/0:er_1 twins/0:seqfft twins/0:er
  twins/1:zero_shot twins/1:clare twins/1:er_1 twins/1:er twins/1:seqfft twins/1:per_task_ref
  twins/2:zero_shot twins/2:clare twins/2:er_1 twins/2:er twins/2:seqfft twins/2:per_task_ref
)
lane() {
  for entry in "${RUNS[@]}"; do
    bench=${entry%%/*}
    run=${entry#*/}
    log="docs/results/$bench/logs/${run/:/_}.log"
    mkdir -p "docs/results/$bench/logs"
    # Appended, not truncated: the lane that skips a run going on in the other lane must not empty its log.
    bash "docs/results/$bench/run.sh" ${run/:/ } >> "$log" 2>&1 || echo "$entry failed: see $log" >&2
  done
}
lane &
sleep 5
lane &
wait
