#!/usr/bin/env bash
# The twins report on every finished results file (NAME_seedSEED.json; unfinished runs' .partial.json
# are left out): clare bench report into report/ (report.md and its plots) and the twins targets of
# python -m clare.bench.targets into report/targets.json. Until every method has its three seeds the
# report is interim: report/FILES lists the files it read. Usage, from the repository root after
# `make venv`: bash docs/results/twins/report.sh
set -euo pipefail
dir=docs/results/twins
files=("$dir"/*_seed?.json)
mkdir -p "$dir/report"
.venv/bin/clare bench report "${files[@]}" --out "$dir/report"
.venv/bin/python -m clare.bench.targets --suite twins "${files[@]}" > "$dir/report/targets.json"
printf '%s\n' "${files[@]##*/}" > "$dir/report/FILES"
echo "report of ${#files[@]} files: $dir/report/report.md, $dir/report/targets.json"
