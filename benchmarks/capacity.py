"""Capacity figures of docs/deploy.md: act requests per second of one API process, and the minutes one
worker takes to train a stage, per preset.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/capacity.py [--presets tiny,small]
[--clients 1,4,16] [--seconds 20] [--episodes 20] [--json-out FILE]``.

Act: one ``clare serve`` process (uvicorn, one torch thread, auth on) on loopback serves a policy of
each preset (Meta-World state observations, version 0); client threads in this process keep
``clients`` requests in flight for ``seconds`` each, in msgpack, and the completed requests per second
and the latencies are reported. Stage: the worker's own ``run_stage_job`` (as ``clare worker`` runs
it, one torch thread) trains one stage with the default hyper-parameters (the CLARE small preset) on
scripted Meta-World demonstrations of ``reach``, and its phases are reported from the stage's
``timings``. Both compete with whatever else the machine runs: report ``uptime`` beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clare.data import FeatureSchema  # noqa: E402
from clare_client import msgpack_numpy  # noqa: E402

SAWYER = FeatureSchema(state_dim=39, action_dim=4)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def start_api(data_dir: Path, port: int) -> subprocess.Popen[bytes]:
    """``clare serve`` as an operator runs it (no embedded worker: act needs none)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLARE_")}
    env.update(CLARE_DATA_DIR=str(data_dir), CLARE_LOG_LEVEL="WARNING", OMP_NUM_THREADS="1")
    clare = Path(sys.executable).parent / "clare"
    command = [str(clare), "serve", "--host", "127.0.0.1", "--port", str(port), "--no-worker"]
    process = subprocess.Popen(command, env=env, start_new_session=True)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return process
        except httpx.TransportError:
            if process.poll() is not None:
                raise RuntimeError("the API process exited during start-up") from None
        time.sleep(0.3)
    os.killpg(process.pid, signal.SIGKILL)
    raise RuntimeError("the API did not come up within 180 s")


def load(url: str, key: str, body: bytes, clients: int, seconds: float) -> dict[str, float]:
    """``clients`` threads, each posting ``body`` back to back for ``seconds``: requests/s, latency."""
    headers = {"Authorization": f"Bearer {key}", "Content-Type": "application/msgpack"}
    latencies: list[float] = []
    lock = threading.Lock()
    start_at = time.monotonic() + 1.0

    def client() -> None:
        with httpx.Client(headers=headers, timeout=60) as session:
            session.post(url, content=body).raise_for_status()  # connection and model warm
            while time.monotonic() < start_at:
                time.sleep(0.01)
            mine = []
            while time.monotonic() < start_at + seconds:
                began = time.perf_counter()
                session.post(url, content=body).raise_for_status()
                mine.append(time.perf_counter() - began)
            with lock:
                latencies.extend(mine)

    threads = [threading.Thread(target=client) for _ in range(clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    ms = np.asarray(latencies) * 1e3
    return {
        "clients": clients,
        "requests_per_s": len(latencies) / seconds,
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
    }


def act_capacity(presets: list[str], clients: list[int], seconds: float, scratch: Path) -> dict[str, Any]:
    from clare_cli.demo import admin_key

    data_dir = scratch / "api"
    key = admin_key(data_dir)
    port = free_port()
    process = start_api(data_dir, port)
    rng = np.random.default_rng(0)
    observation = {"observation.state": rng.normal(size=SAWYER.state_dim).astype(np.float32)}
    body = msgpack_numpy.packb({"observation": observation, "task": "reach the goal", "seed": 0})
    results: dict[str, Any] = {}
    try:
        with httpx.Client(
            base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {key}"}
        ) as api:
            for preset in presets:
                spec = {"name": f"arm-{preset}", "feature_schema": SAWYER.to_dict(), "preset": preset}
                api.post("/v1/policies", json=spec, timeout=300).raise_for_status()
                url = f"http://127.0.0.1:{port}/v1/policies/arm-{preset}/act"
                results[preset] = [load(url, key, body, n, seconds) for n in clients]
                for row in results[preset]:
                    print(
                        f"act {preset}: {row['clients']:>2} clients  {row['requests_per_s']:7.1f} req/s  "
                        f"p50 {row['p50_ms']:6.1f} ms  p99 {row['p99_ms']:6.1f} ms",
                        flush=True,
                    )
    finally:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait(timeout=60)
    return results


def stage_capacity(presets: list[str], episodes: int, scratch: Path) -> dict[str, Any]:
    import torch
    from fastapi.testclient import TestClient

    from clare.continual import ClareConfig
    from clare.data.hdf5 import write_hdf5
    from clare.sim.demos import generate_demos
    from clare_client.protocol import Role
    from service.app import create_app
    from service.core.config import Settings
    from service.jobs.queue import InProcessQueue
    from service.registry import migrate
    from service.registry.keys import create_api_key
    from service.registry.session import session_scope
    from worker.pipeline import run_stage_job

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    demos = write_hdf5(generate_demos("reach", episodes, "state", seed=0), scratch / "reach.hdf5")
    results: dict[str, Any] = {}
    for preset in presets:
        settings = Settings(data_dir=scratch / f"stage-{preset}")
        settings.ensure_dirs()
        migrate.upgrade(settings.database_url)
        with session_scope(settings.database_url) as session:
            key = create_api_key(session, Role.admin, "capacity")[1]
        queue = InProcessQueue()
        headers = {"Authorization": f"Bearer {key}"}
        with TestClient(create_app(settings, queue=queue, migrate_db=False), headers=headers) as api:
            spec = {"name": "arm", "feature_schema": SAWYER.to_dict(), "preset": preset}
            api.post("/v1/policies", json=spec).raise_for_status()
            with demos.open("rb") as handle:
                uploaded = api.post("/v1/policies/arm/datasets", files={"file": ("reach.hdf5", handle)})
            uploaded.raise_for_status()
            stage = api.post("/v1/policies/arm/stages", json={"dataset_id": uploaded.json()["id"]})
            stage.raise_for_status()
            began = time.perf_counter()
            outcome = run_stage_job(stage.json()["id"], settings)
            seconds = time.perf_counter() - began
            row = api.get("/v1/policies/arm/stages/1").json()
        assert list(outcome.finished.values()) == ["ready"], (outcome, row["error"])
        timings = row["timings"].items()
        phases = {k: round(float(v), 1) for k, v in timings if k != "attempt" and isinstance(v, int | float)}
        defaults = ClareConfig.preset("small")
        hyper = {k: getattr(defaults, k) for k in ("adapter_steps", "discriminator_steps", "adapter_batch")}
        results[preset] = {
            "minutes": seconds / 60,
            "phases_s": phases,
            "frames": uploaded.json()["num_frames"],
        }
        results[preset].update(hyper)
        print(f"stage {preset}: {seconds / 60:.2f} min ({phases}, {hyper})", flush=True)
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="tiny,small", help="Policy presets, comma-separated.")
    parser.add_argument("--clients", default="1,4,16", help="Concurrent act clients, comma-separated.")
    parser.add_argument("--seconds", type=float, default=20.0, help="Seconds of load per client count.")
    parser.add_argument("--episodes", type=int, default=20, help="Demonstrations in the stage's dataset.")
    parser.add_argument("--skip", choices=["act", "stage"], default=None, help="Leave one measurement out.")
    parser.add_argument("--json-out", type=Path, default=None, help="Also write the results here.")
    args = parser.parse_args()
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    results: dict[str, Any] = {
        "uptime_before": subprocess.run(["uptime"], capture_output=True, text=True).stdout
    }
    with tempfile.TemporaryDirectory(prefix="clare-capacity-") as scratch:
        if args.skip != "act":
            clients = [int(n) for n in args.clients.split(",")]
            results["act"] = act_capacity(presets, clients, args.seconds, Path(scratch))
        if args.skip != "stage":
            results["stage"] = stage_capacity(presets, args.episodes, Path(scratch))
    results["uptime_after"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout
    print(results["uptime_before"].strip(), "|", results["uptime_after"].strip())
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
