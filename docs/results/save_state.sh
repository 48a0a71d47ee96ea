#!/usr/bin/env bash
# Commits what unfinished benchmark runs have learned, so they continue on another machine: for every
# NAME.state/ beside a NAME.partial.json under the folders given, its run.json and its newest stage
# (RunState keeps only that one), and the partial results. Run it before leaving a machine; on the next,
# the same run.sh or queue.sh command resumes each run after its last finished stage. A full model's
# state is about 20 MB (the small preset); CLARE's holds only its adapters and discriminators.
# Usage, from the repository root: bash docs/results/save_state.sh DIR [DIR ...]
set -euo pipefail
paths=()
for dir in "$@"; do
  for partial in "$dir"/*.partial.json; do
    [ -e "$partial" ] || continue
    state="${partial%.partial.json}.state"
    [ -d "$state" ] && paths+=("$state")
    paths+=("$partial")
  done
done
if [ "${#paths[@]}" -eq 0 ]; then echo "no unfinished run under $*"; exit 0; fi
git add -f -- "${paths[@]}"
git commit -q -m "results: the learned state of unfinished runs ($(printf '%s ' "${paths[@]##*/}")), to continue elsewhere" \
  -- "${paths[@]}"
git log --oneline -1
