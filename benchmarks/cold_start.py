"""Cold start of the API (``make bench``): how long a fresh process takes to import the project, and
how long ``clare serve`` takes from its start to answering /healthz, to the API answering behind it,
and to /readyz ready.

Each figure is a fresh process, repeated; the median is reported beside the fastest, with the
machine's load average before and after (the figures scale with it on a shared machine). Targets
(issue 25): /healthz within 5 s of ``clare serve``; the first import under 3 s. The imports measured:
``clare_cli`` (what the ``clare`` command imports before it runs a command), ``clare_client`` (a
robot's SDK) and ``service.app`` (the whole API, which ``clare serve`` imports behind /healthz since
service.starting, and which loads torch only when it first loads a model: tests/test_import_weight.py).
``clare serve`` runs as a new user starts it: the embedded defaults, in an empty temporary data
directory, with its embedded worker (/readyz waits for a worker consuming every queue).

    OMP_NUM_THREADS=1 python benchmarks/cold_start.py [--repeats 3] [--workers 1] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEALTHZ_TARGET_S = 5.0
IMPORT_TARGET_S = 3.0
IMPORTS = ("clare_cli", "clare_client", "service.app")


def _env(data_dir: Path | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLARE_")}
    paths = [str(ROOT), str(ROOT / "client"), env.get("PYTHONPATH", "")]
    env["PYTHONPATH"] = os.pathsep.join(p for p in paths if p)
    env.setdefault("OMP_NUM_THREADS", "1")
    if data_dir is not None:
        env["CLARE_DATA_DIR"] = str(data_dir)
    return env


def time_import(module: str) -> float:
    """Seconds a fresh interpreter takes to import ``module`` (the interpreter's own start excluded)."""
    code = f"import time; t = time.perf_counter(); import {module}; print(time.perf_counter() - t)"
    done = subprocess.run(
        [sys.executable, "-c", code], env=_env(), capture_output=True, text=True, check=True
    )
    return float(done.stdout.strip().splitlines()[-1])


def _status(port: int, path: str) -> int | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=2) as response:
            return int(response.status)
    except urllib.error.HTTPError as error:
        return int(error.code)
    except OSError:
        return None


def time_serve(workers: int = 1, timeout_s: float = 180.0) -> tuple[float, float, float]:
    """Seconds from starting ``clare serve`` to /healthz 200, to the API answering (401 without a key,
    where the starting shell answers 503), and to /readyz 200."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = int(sock.getsockname()[1])
    with tempfile.TemporaryDirectory(prefix="clare-cold-") as directory:
        command = [sys.executable, "-c", "from clare_cli import app; app()", "serve", "--port", str(port)]
        command += ["--workers", str(workers)]
        started = time.perf_counter()
        process = subprocess.Popen(
            command, env=_env(Path(directory)), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        healthz = built = readyz = None
        try:
            while readyz is None and time.perf_counter() - started < timeout_s:
                if process.poll() is not None:
                    raise RuntimeError(f"clare serve exited with {process.returncode}")
                if healthz is None and _status(port, "/healthz") == 200:
                    healthz = time.perf_counter() - started
                if healthz is not None and built is None and _status(port, "/v1/policies") == 401:
                    built = time.perf_counter() - started
                if built is not None and _status(port, "/readyz") == 200:
                    readyz = time.perf_counter() - started
                time.sleep(0.05)
        finally:
            process.terminate()  # clare serve stops its worker too
            process.wait(timeout=90)
        if healthz is None or built is None or readyz is None:
            raise RuntimeError(f"clare serve was not ready within {timeout_s:.0f} s")
        return healthz, built, readyz


def summary(values: list[float]) -> dict[str, float]:
    return {"median_s": statistics.median(values), "fastest_s": min(values), "runs": len(values)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=1, help="API processes of clare serve.")
    parser.add_argument("--json", type=Path, default=None, help="Also write the figures here.")
    args = parser.parse_args()
    load_before = os.getloadavg()
    imports: dict[str, list[float]] = {module: [] for module in IMPORTS}
    healthz: list[float] = []
    built: list[float] = []
    readyz: list[float] = []
    for repeat in range(args.repeats):
        for module in IMPORTS:
            imports[module].append(time_import(module))
        up, answering, ready = time_serve(args.workers)
        healthz.append(up)
        built.append(answering)
        readyz.append(ready)
        print(
            f"run {repeat + 1}: "
            + ", ".join(f"import {m} {imports[m][-1]:.2f} s" for m in IMPORTS)
            + f", serve: /healthz {up:.2f} s, the API {answering:.2f} s, /readyz {ready:.2f} s",
            flush=True,
        )
    load_after = os.getloadavg()
    result = {
        "cpus": os.cpu_count(),
        "workers": args.workers,
        "load_average_before": load_before,
        "load_average_after": load_after,
        "imports": {module: summary(values) for module, values in imports.items()},
        "serve_healthz": summary(healthz),
        "serve_api_built": summary(built),
        "serve_readyz": summary(readyz),
        "targets": {"healthz_s": HEALTHZ_TARGET_S, "import_s": IMPORT_TARGET_S},
    }
    print(json.dumps(result, indent=2))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    met = result["serve_healthz"]["median_s"] <= HEALTHZ_TARGET_S
    met = met and all(result["imports"][name]["median_s"] <= IMPORT_TARGET_S for name in IMPORTS)
    print(
        f"/healthz within {HEALTHZ_TARGET_S:.0f} s and every import ({', '.join(IMPORTS)}) under "
        f"{IMPORT_TARGET_S:.0f} s: {'met' if met else 'missed'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
