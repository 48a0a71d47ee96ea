"""HTTP act latency (p50/p99; JSON and msgpack; 1 and 8 concurrent clients) beside in-process
inference of the same model, in one run.

Run: ``.venv/bin/python benchmarks/act_latency.py [--requests 200] [--preset tiny] [--obs state|rgb]``.
The API runs as its own process under uvicorn on loopback (auth on, a robot key), so client and
server do not share a GIL. Inference is a CLARE base model (version 0) with random weights; the
target is a p50 HTTP overhead under 3 ms over in-process ``predict_with_routing`` (what act runs) for
state observations with one client.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import torch
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clare.continual import ClarePolicy  # noqa: E402
from clare.data import FeatureSchema  # noqa: E402
from service import msgpack_numpy  # noqa: E402

SCHEMAS = {"state": FeatureSchema(39, 4), "rgb": FeatureSchema(18, 4, {"corner3": (64, 64)})}
TARGET_OVERHEAD_MS = 3.0
SERVER = """
import sys, torch, uvicorn
from service.app import create_app
from service.core.config import get_settings
torch.set_num_threads(int(sys.argv[2]))
uvicorn.run(create_app(get_settings()), host="127.0.0.1", port=int(sys.argv[1]), log_level="warning",
            access_log=False)
"""


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def percentiles(samples_s: list[float]) -> tuple[float, float]:
    ms = np.asarray(samples_s) * 1e3
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def observation(schema: FeatureSchema, rng: np.random.Generator) -> dict:
    obs = {"observation.state": rng.normal(size=schema.state_dim).astype(np.float32)}
    for cam, (h, w) in schema.cameras.items():
        obs[schema.image_key(cam)] = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    return obs


def encode(obs: dict, encoding: str) -> tuple[bytes, str]:
    body = {"task": "push the puck past the wall", "seed": 0}
    if encoding == "msgpack":
        return msgpack_numpy.packb({**body, "observation": obs}), "application/msgpack"
    return json.dumps(
        {**body, "observation": {k: v.tolist() for k, v in obs.items()}}
    ).encode(), "application/json"


def start_server(data_dir: Path, port: int, threads: int) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLARE_")}
    env.update(CLARE_DATA_DIR=str(data_dir), CLARE_LOG_LEVEL="WARNING", PYTHONPATH=str(ROOT))
    process = subprocess.Popen([sys.executable, "-c", SERVER, str(port), str(threads)], env=env, cwd=ROOT)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1)
            return process
        except httpx.TransportError:
            if process.poll() is not None:
                raise RuntimeError("the API process exited during start-up") from None
            time.sleep(0.2)
    process.terminate()
    raise RuntimeError("the API did not come up within 120 s")


def http_run(
    url: str, key: str, body: bytes, content_type: str, requests: int, clients: int, label: str
) -> list[float]:
    headers = {"Authorization": f"Bearer {key}", "Content-Type": content_type}
    latencies: list[float] = []
    lock = threading.Lock()
    bar = tqdm(total=requests, desc=label, leave=False)

    def client(count: int) -> None:
        with httpx.Client(headers=headers, timeout=60) as session:
            session.post(url, content=body).raise_for_status()  # warm connection
            for _ in range(count):
                start = time.perf_counter()
                response = session.post(url, content=body)
                elapsed = time.perf_counter() - start
                response.raise_for_status()
                with lock:
                    latencies.append(elapsed)
                    bar.update()

    share = [requests // clients + (i < requests % clients) for i in range(clients)]
    threads = [threading.Thread(target=client, args=(n,)) for n in share]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    bar.close()
    return latencies


def paired(
    model: ClarePolicy,
    batch: dict,
    url: str,
    key: str,
    body: bytes,
    content_type: str,
    requests: int,
    label: str,
) -> tuple[list[float], list[float], list[dict[str, float]]]:
    """One client: each round runs the in-process call, then the same observation over HTTP, so load
    from other processes hits both alike. Returns in-process and HTTP latencies and the server's timing."""
    headers = {"Authorization": f"Bearer {key}", "Content-Type": content_type}
    local: list[float] = []
    remote: list[float] = []
    server: list[dict[str, float]] = []
    with httpx.Client(headers=headers, timeout=60) as session, torch.inference_mode():
        for _ in range(5):
            model.predict_with_routing(batch, seed=0)
            session.post(url, content=body).raise_for_status()
        for _ in tqdm(range(requests), desc=label, leave=False):
            start = time.perf_counter()
            model.predict_with_routing(batch, seed=0)
            local.append(time.perf_counter() - start)
            start = time.perf_counter()
            response = session.post(url, content=body)
            remote.append(time.perf_counter() - start)
            response.raise_for_status()
            decoded = (
                msgpack_numpy.unpackb(response.content) if "msgpack" in content_type else response.json()
            )
            server.append(decoded["timing"])
    return local, remote, server


def chunk_only(model: ClarePolicy, batch: dict, requests: int) -> list[float]:
    latencies = []
    with torch.inference_mode():
        for _ in range(5):
            model.predict_action_chunk(batch, seed=0)
        for _ in tqdm(range(requests), desc="in-process predict_action_chunk", leave=False):
            start = time.perf_counter()
            model.predict_action_chunk(batch, seed=0)
            latencies.append(time.perf_counter() - start)
    return latencies


def row(latencies: list[float], **extra: float) -> dict[str, float]:
    p50, p99 = percentiles(latencies)
    return {"p50_ms": p50, "p99_ms": p99, **extra}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=200, help="Requests per configuration.")
    parser.add_argument("--preset", default="tiny", choices=["tiny", "small", "paper"])
    parser.add_argument("--obs", default="state", choices=sorted(SCHEMAS))
    parser.add_argument("--threads", type=int, default=1, help="torch threads in client and server.")
    parser.add_argument("--json-out", type=Path, default=None, help="Also write the results here.")
    args = parser.parse_args()

    from clare.continual import load_version
    from service.core.config import Settings
    from service.core.security import Role, create_api_key
    from service.observations import Observation
    from service.registry import migrate
    from service.registry.session import session_scope
    from service.store import LocalStore, materialize

    torch.set_num_threads(args.threads)
    schema = SCHEMAS[args.obs]
    results: dict[str, dict[str, float]] = {}
    overheads: dict[str, float] = {}
    in_server: dict[str, float] = {}  # decode + validation + lookup, inside the server's own timing
    with tempfile.TemporaryDirectory(prefix="clare-bench-") as scratch:
        data_dir = Path(scratch) / "clare"
        settings = Settings(data_dir=data_dir)
        settings.ensure_dirs()
        migrate.upgrade(settings.database_url)
        with session_scope(settings.database_url) as session:
            admin = create_api_key(session, Role.admin, "bench-admin")[1]
            robot = create_api_key(session, Role.robot, "bench-robot")[1]
        port = free_port()
        server = start_server(data_dir, port, args.threads)
        try:
            base = f"http://127.0.0.1:{port}"
            created = httpx.post(
                f"{base}/v1/policies",
                headers={"Authorization": f"Bearer {admin}"},
                json={
                    "name": "bench",
                    "feature_schema": schema.to_dict(),
                    "preset": args.preset,
                    "overrides": {"text_encoder": "hashed"},
                },
                timeout=300,
            )
            created.raise_for_status()
            base_key = created.json()["base_artifact"]
            model = load_version(
                materialize(LocalStore(settings.artifact_root), base_key, Path(scratch) / "m"), []
            )
            obs = observation(schema, np.random.default_rng(0))
            images = {cam: obs[schema.image_key(cam)] for cam in schema.camera_names}
            batch = Observation(obs["observation.state"], "push the puck past the wall", images).batch(schema)
            url = f"{base}/v1/policies/bench/act"

            results["in-process predict_action_chunk"] = row(chunk_only(model, batch, args.requests))
            for encoding in ("json", "msgpack"):
                body, content_type = encode(obs, encoding)
                label = f"HTTP {encoding}, 1 client"
                local, remote, timing = paired(
                    model, batch, url, robot, body, content_type, args.requests, label
                )
                results[f"in-process predict_with_routing ({encoding} pairs)"] = row(local)
                results[label] = row(remote, body_bytes=float(len(body)))
                for part in ("inference_ms", "total_ms"):
                    results[f"  server-reported {part} ({encoding})"] = row([t[part] / 1e3 for t in timing])
                overheads[encoding] = float(np.median(np.asarray(remote) - np.asarray(local)) * 1e3)
                in_server[encoding] = float(np.median([t["total_ms"] - t["inference_ms"] for t in timing]))
                label = f"HTTP {encoding}, 8 clients"
                latencies = http_run(url, robot, body, content_type, args.requests, 8, label)
                results[label] = row(latencies, body_bytes=float(len(body)))
        finally:
            server.terminate()
            server.wait(timeout=30)

    print(
        f"\nact latency: preset={args.preset}, obs={args.obs}, {args.requests} requests each, "
        f"torch threads={args.threads} (client and server), cpus={os.cpu_count()}"
    )
    print(f"{'configuration':48s} {'p50 ms':>9s} {'p99 ms':>9s}")
    for label, values in results.items():
        print(f"{label:48s} {values['p50_ms']:9.2f} {values['p99_ms']:9.2f}")
    verdict = all(v < TARGET_OVERHEAD_MS for v in overheads.values())
    print(
        "p50 HTTP overhead over in-process predict_with_routing (median of paired differences, 1 client): "
        + ", ".join(f"{enc} {ms:.2f} ms" for enc, ms in overheads.items())
        + f"; target < {TARGET_OVERHEAD_MS} ms for state observations: {'MET' if verdict else 'MISSED'}"
    )
    print(
        "of which inside the server (total_ms - inference_ms, median): "
        + ", ".join(f"{enc} {ms:.2f} ms" for enc, ms in in_server.items())
    )
    if args.json_out:
        summary = {"results": results, "overhead_p50_ms": overheads, "in_server_p50_ms": in_server}
        args.json_out.write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
