"""Peak memory of uploads at the upload limit: bombs and a valid dataset (``make bench``).

Each upload of tests/test_upload_memory.py is built and sent to a fresh API in a subprocess with a
4 MiB upload limit; recorded are the API process's peak RSS growth over the upload, the peak RSS of
the dataset reader it started, and their sum against the bound (2 x the limit + 512 MiB).

    OMP_NUM_THREADS=1 python benchmarks/upload_memory.py [--json docs/results/upload_memory.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.test_upload_memory import BOUND, LIMIT, UPLOADS, measure  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="Write the figures here.")
    args = parser.parse_args()
    rows = {}
    for name in sorted(UPLOADS):
        with tempfile.TemporaryDirectory() as scratch:
            rows[name] = measure(name, Path(scratch))
        row = rows[name]
        total = int(row["grown"] or 0) + int(row["reader"] or 0)
        row["total_bytes"] = total
        grown, reader = int(row["grown"] or 0) / 2**20, int(row["reader"] or 0) / 2**20
        print(
            f"{name:26s} {row['upload_bytes']:>9} B uploaded -> {row['status']} {row['code'] or ''}: "
            f"API +{grown:.1f} MiB, reader {reader:.1f} MiB (bound {BOUND / 2**20:.0f} MiB)",
            flush=True,
        )
    within = all(int(row["total_bytes"]) <= BOUND for row in rows.values())
    if args.json:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        result = {
            "command": "OMP_NUM_THREADS=1 python benchmarks/upload_memory.py --json " + str(args.json),
            "commit": commit.stdout.strip(),
            "load_average": os.getloadavg(),
            "upload_limit_bytes": LIMIT,
            "bound_bytes": BOUND,
            "within_bound": within,
            "uploads": rows,
        }
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if within else 1


if __name__ == "__main__":
    sys.exit(main())
