#!/usr/bin/env bash
# Commits the benchmark results written so far, stage by stage: every few minutes, each results file
# (finished NAME.json and in-progress NAME.partial.json) under the folders given that changed since the
# last commit, in a commit of its own that names the files. Only those paths are committed, so other
# work staged in the same checkout is left alone; a busy index (another git command) is retried later.
# Usage, from the repository root: bash docs/results/commit_progress.sh [SECONDS] DIR [DIR ...]
# A run's learned state (NAME.state/) is not committed here: it is large; commit the newest one by hand
# (git add -f) before leaving a machine, so the run can continue on another (docs/results/README.md).
# Once a run finishes, the committed state it deleted leaves the index with its NAME.json, and so
# does its NAME.partial.json.
set -uo pipefail
EVERY=${1:-600}
shift
while true; do
  mapfile -t status < <(git status --porcelain --untracked-files=all --ignored -- "$@" | awk '{print $NF}')
  changed=()
  named=""
  for path in "${status[@]}"; do
    case "$path" in
      */logs/*) ;;
      # A finished run (NAME.json written) deletes its NAME.state/: the deletions go with its results.
      *.state/*) [ -f "${path%%.state/*}.json" ] && [ ! -e "$path" ] && changed+=("$path") ;;
      *.json) changed+=("$path") && named+="${path##*/} " ;;
    esac
  done
  if [ "${#changed[@]}" -gt 0 ]; then
    git add -f -- "${changed[@]}" 2>/dev/null \
      && git commit -q -m "results: ${named}(stage-by-stage progress)" \
        -- "${changed[@]}" 2>/dev/null \
      || echo "$(date -Is) commit deferred (index busy)" >&2
  fi
  sleep "$EVERY"
done
