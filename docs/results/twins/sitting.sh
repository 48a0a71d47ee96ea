#!/usr/bin/env bash
# What one sitting of the twins benchmark runs, on a fresh machine after `make venv`, from the
# repository root: the paired CW10 ER run on one core while the twins base pre-trains (or resumes from
# base.state/) on the other, then, once the base is published, the whole queue (queue.sh) on both.
# Every part resumes where the last sitting stopped, and a run already going is left alone (run.sh
# locks it), so rerunning this is safe. Before leaving the machine: bash docs/results/twins/save_base.sh
# (while the base is unfinished) and bash docs/results/save_state.sh docs/results/twins docs/results/cw10_paired.
# Usage: nohup setsid bash docs/results/twins/sitting.sh > .clare/sitting.log 2>&1 &
set -uo pipefail
mkdir -p docs/results/cw10_paired/logs .clare
if [ ! -f docs/results/twins/base/model.safetensors ]; then
  nice -n 10 bash docs/results/cw10_paired/run.sh 0 er > docs/results/cw10_paired/logs/0_er.log 2>&1 &
  bash docs/results/twins/make_base.sh || { echo "the twins base failed: see above" >&2; exit 1; }
fi
bash docs/results/twins/queue.sh
wait
