"""Act latency and throughput with 1, 8 and 32 concurrent robots (HTTP msgpack and the websocket),
beside in-process inference of the same model, in one run, for each preset asked.

Run: ``.venv/bin/python benchmarks/act_latency.py [--requests 200] [--presets tiny,small] [--obs state]``.
The API runs as its own process under uvicorn on loopback (auth on, a robot key), so clients and
server do not share a GIL; every client is a thread with its own connection, sending its next
observation as soon as it has the answer to the last one (a robot's control loop). HTTP clients use
what ``ClareClient`` uses for act (clare_client.keepalive: one kept-alive HTTP/1.1 connection);
the overhead of the same POSTs through an httpx.Client is measured beside it. A second API
process with batching off (``CLARE_ACT_MAX_BATCH=1``, how act was served before) runs the same
clients, side by side. Inference is a CLARE base model (version 0) with random weights.

Beside them, the model's own cost of one batched call of each size, in process: with n clients in one
batch, p50 cannot be below cost(n)/cost(1) of a single call's, nor throughput above n*cost(1)/cost(n).

Targets (issue 16), as ratios within this run: with 8 clients, p50 <= 1.5x and throughput >= 4x the
single client's (HTTP msgpack); 32 clients without errors; the p50 msgpack HTTP overhead over
in-process ``predict_with_routing`` (what act runs) < 2 ms for state observations on a quiet machine,
the websocket's beside it. The machine's load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import torch
from tqdm import tqdm
from websockets.sync.client import ClientConnection, connect

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clare.continual import ClarePolicy  # noqa: E402
from clare.data import FeatureSchema  # noqa: E402
from clare_client import msgpack_numpy  # noqa: E402
from clare_client.keepalive import KeepAlive, KeepAliveTimeout, KeepAliveUnavailable  # noqa: E402
from service.serving import openpi_codec  # noqa: E402

SCHEMAS = {"state": FeatureSchema(39, 4), "rgb": FeatureSchema(18, 4, {"corner3": (64, 64)})}
TARGET_OVERHEAD_MS = 2.0
TARGET_P50_RATIO = 1.5
TARGET_THROUGHPUT_RATIO = 4.0
MSGPACK = "application/msgpack"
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


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cpus"


def observation(schema: FeatureSchema, rng: np.random.Generator) -> dict:
    obs = {"observation.state": rng.normal(size=schema.state_dim).astype(np.float32)}
    for cam, (h, w) in schema.cameras.items():
        obs[schema.image_key(cam)] = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    return obs


def encode(obs: dict, encoding: str, seed: int = 0) -> tuple[bytes, str]:
    body = {"task": "push the puck past the wall", "seed": seed}
    if encoding == "openpi":  # what openpi's client sends: flat keys, the instruction as the prompt
        frame = {"observation/" + key.split(".", 1)[1].removeprefix("images."): v for key, v in obs.items()}
        return openpi_codec.pack({**frame, "prompt": body["task"], "seed": seed}), "openpi"
    if encoding == "msgpack":
        return msgpack_numpy.packb({**body, "observation": obs}), MSGPACK
    return json.dumps(
        {**body, "observation": {k: v.tolist() for k, v in obs.items()}}
    ).encode(), "application/json"


def registry_with_keys(data_dir: Path) -> tuple[str, str]:
    """A migrated registry under ``data_dir`` and the secrets of an admin key and a robot key."""
    from clare_client.protocol import Role
    from service.core.config import Settings
    from service.registry import migrate
    from service.registry.keys import create_api_key
    from service.registry.session import session_scope

    settings = Settings(data_dir=data_dir)
    settings.ensure_dirs()
    migrate.upgrade(settings.database_url)
    with session_scope(settings.database_url) as session:
        admin = create_api_key(session, Role.admin, "bench-admin")[1]
        return admin, create_api_key(session, Role.robot, "bench-robot")[1]


def start_server(data_dir: Path, port: int, threads: int, **settings: str) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLARE_")}
    env.update(CLARE_DATA_DIR=str(data_dir), CLARE_LOG_LEVEL="WARNING", PYTHONPATH=str(ROOT))
    env.update({f"CLARE_{k.upper()}": v for k, v in settings.items()})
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


class Robot:
    """One client with its own persistent connection: the client's kept-alive HTTP connection
    (``http``), an httpx.Client (``httpx``), the act websocket, or the openpi websocket (``openpi``, as
    openpi's client connects: an Api-Key header, openpi's msgpack-numpy)."""

    def __init__(self, base: str, policy: str, key: str, transport: str) -> None:
        self.transport = transport
        self.path = f"/v1/policies/{policy}/act"
        self.url = base + self.path
        auth = {"Authorization": f"Bearer {key}"}
        self.http: httpx.Client | None = None
        self.lean: KeepAlive | None = None
        self.socket: ClientConnection | None = None
        self._stack = contextlib.ExitStack()
        self.openpi = transport == "openpi"
        if transport == "websocket":
            self.socket = self._stack.enter_context(
                connect("ws" + self.url[len("http") :] + "/ws", additional_headers=auth, max_size=None)
            )
            self.metadata = msgpack_numpy.unpackb(self.socket.recv())
        elif self.openpi:
            url = "ws" + base[len("http") :] + f"/v1/policies/{policy}/openpi"
            headers = {"Authorization": f"Api-Key {key}"}
            self.socket = self._stack.enter_context(
                connect(url, additional_headers=headers, max_size=None, compression=None)
            )
            self.metadata = openpi_codec.unpack(self.socket.recv())
        elif transport == "httpx":
            self.http = httpx.Client(headers=auth, timeout=120)
        else:
            self.lean = KeepAlive(base, auth, timeout=120)

    def act(self, body: bytes, content_type: str) -> dict:
        """One round trip; raises on any error answer."""
        if self.socket is not None:
            self.socket.send(body)
            answer = self.socket.recv()
            if isinstance(answer, str):  # the openpi socket's error frame
                raise RuntimeError(answer)
            reply = openpi_codec.unpack(answer) if self.openpi else msgpack_numpy.unpackb(answer)
            if "error" in reply:
                raise RuntimeError(reply["error"])
            return reply
        if self.lean is not None:
            answer = self.lean.post(self.path, body, content_type)
            if answer.status >= 400:
                raise RuntimeError(f"HTTP {answer.status}: {answer.body[:200]!r}")
            return msgpack_numpy.unpackb(answer.body) if content_type == MSGPACK else json.loads(answer.body)
        assert self.http is not None
        response = self.http.post(self.url, content=body, headers={"Content-Type": content_type})
        response.raise_for_status()
        return msgpack_numpy.unpackb(response.content) if content_type == MSGPACK else response.json()

    def close(self) -> None:
        self._stack.close()
        if self.http is not None:
            self.http.close()
        if self.lean is not None:
            self.lean.close()


@dataclass
class Run:
    latencies: list[float]
    wall_s: float
    errors: int
    batch_sizes: list[int]

    def row(self) -> dict[str, float]:
        ms = np.asarray(self.latencies) * 1e3
        return {
            "p50_ms": float(np.percentile(ms, 50)) if len(ms) else float("nan"),
            "p99_ms": float(np.percentile(ms, 99)) if len(ms) else float("nan"),
            "throughput_per_s": len(ms) / self.wall_s,
            "errors": float(self.errors),
            "mean_batch": float(np.mean(self.batch_sizes)) if self.batch_sizes else float("nan"),
        }


def merged(runs: list[Run]) -> Run:
    """The rounds of one row as one run: all latencies, the wall times added up."""
    return Run(
        [x for r in runs for x in r.latencies],
        sum(r.wall_s for r in runs),
        sum(r.errors for r in runs),
        [x for r in runs for x in r.batch_sizes],
    )


def ratios(runs: list[Run], ones: list[Run]) -> tuple[float, float, str]:
    """Median over rounds of p50(n)/p50(1) and throughput(n)/throughput(1), and their ranges."""
    p50 = [r.row()["p50_ms"] / o.row()["p50_ms"] for r, o in zip(runs, ones, strict=True)]
    throughput = [
        r.row()["throughput_per_s"] / o.row()["throughput_per_s"] for r, o in zip(runs, ones, strict=True)
    ]
    spread = (
        f"rounds: p50 {min(p50):.2f}-{max(p50):.2f}x, throughput {min(throughput):.2f}-{max(throughput):.2f}x"
    )
    return float(np.median(p50)), float(np.median(throughput)), spread


def concurrent(
    base: str,
    policy: str,
    key: str,
    transport: str,
    bodies: list[bytes],
    content_type: str,
    requests: int,
    clients: int,
) -> Run:
    """``clients`` robots in closed loop, ``requests`` answers in all (each sends one first, uncounted);
    robot i sends ``bodies[i % len(bodies)]`` (its own observation and seed)."""
    robots = [Robot(base, policy, key, transport) for _ in range(clients)]
    latencies: list[float] = []
    batch_sizes: list[int] = []
    errors = 0
    lock = threading.Lock()
    barrier = threading.Barrier(clients + 1)
    bar = tqdm(total=requests, desc=f"{policy} {transport} {clients} clients", leave=False)

    def drive(robot: Robot, count: int, body: bytes) -> None:
        nonlocal errors
        robot.act(body, content_type)  # warm
        barrier.wait()
        for _ in range(count):
            start = time.perf_counter()
            try:
                reply = robot.act(body, content_type)
            except (httpx.HTTPError, KeepAliveTimeout, KeepAliveUnavailable, RuntimeError, OSError):
                with lock:
                    errors += 1
                continue
            elapsed = time.perf_counter() - start
            with lock:
                latencies.append(elapsed)
                batch_sizes.append(int(reply["timing"].get("batch_size", 1)))
                bar.update()

    share = [requests // clients + (i < requests % clients) for i in range(clients)]
    threads = [
        threading.Thread(target=drive, args=(robot, count, bodies[i % len(bodies)]))
        for i, (robot, count) in enumerate(zip(robots, share, strict=True))
    ]
    for thread in threads:
        thread.start()
    barrier.wait()
    start = time.perf_counter()
    for thread in threads:
        thread.join()
    wall = time.perf_counter() - start
    bar.close()
    for robot in robots:
        robot.close()
    return Run(latencies, wall, errors, batch_sizes)


def paired(
    model: ClarePolicy,
    batch: dict,
    base: str,
    policy: str,
    key: str,
    body: bytes,
    requests: int,
    openpi_frame: bytes,
) -> dict[str, list[float]]:
    """One client: each remote call (HTTP msgpack, the same through httpx, the websocket, then the
    openpi websocket) comes right after an in-process call on the same observation, so load from other
    processes, and waking the server after the client computed, hit each pair alike. Returns the
    latencies and the server's own timing."""
    http, ws = Robot(base, policy, key, "http"), Robot(base, policy, key, "websocket")
    via_httpx = Robot(base, policy, key, "httpx")
    openpi = Robot(base, policy, key, "openpi")
    times: dict[str, list[float]] = {
        key: []
        for key in (
            "local",
            "http",
            "local_httpx",
            "httpx",
            "local_ws",
            "websocket",
            "local_openpi",
            "openpi",
            "server_total",
            "server_inf",
            "server_decode",
        )
    }

    def local() -> float:
        start = time.perf_counter()
        model.predict_with_routing(batch, seed=0)
        return time.perf_counter() - start

    with torch.inference_mode():
        for _ in range(5):
            model.predict_with_routing(batch, seed=0)
            http.act(body, MSGPACK)
            via_httpx.act(body, MSGPACK)
            ws.act(body, MSGPACK)
            openpi.act(openpi_frame, "openpi")
        for _ in tqdm(range(requests), desc=f"{policy} paired", leave=False):
            times["local"].append(local())
            start = time.perf_counter()
            reply = http.act(body, MSGPACK)
            times["http"].append(time.perf_counter() - start)
            times["server_total"].append(reply["timing"]["total_ms"] / 1e3)
            times["server_inf"].append(reply["timing"]["inference_ms"] / 1e3)
            times["server_decode"].append(reply["timing"]["decode_ms"] / 1e3)
            times["local_httpx"].append(local())
            start = time.perf_counter()
            via_httpx.act(body, MSGPACK)
            times["httpx"].append(time.perf_counter() - start)
            times["local_ws"].append(local())
            start = time.perf_counter()
            ws.act(body, MSGPACK)
            times["websocket"].append(time.perf_counter() - start)
            times["local_openpi"].append(local())
            start = time.perf_counter()
            openpi.act(openpi_frame, "openpi")
            times["openpi"].append(time.perf_counter() - start)
    http.close()
    via_httpx.close()
    ws.close()
    openpi.close()
    return times


def batch_scaling(
    model: ClarePolicy, schema: FeatureSchema, counts: list[int], requests: int
) -> dict[int, list[float]]:
    """The model's own cost of one batched ``predict_with_routing`` of each size (distinct observations
    and seeds), in process: what batching can win at most on this machine."""
    from service.serving.batching import merge
    from service.serving.observations import Observation

    rng = np.random.default_rng(2)
    singles = []
    for _ in range(max(counts)):
        obs = observation(schema, rng)
        images = {cam: obs[schema.image_key(cam)] for cam in schema.camera_names}
        singles.append(
            Observation(obs["observation.state"], "push the puck past the wall", images).batch(schema)
        )
    latencies: dict[int, list[float]] = {}
    with torch.inference_mode():
        for size in counts:
            batch, seeds = merge(singles[:size]), list(range(size))
            model.predict_with_routing(batch, seeds=seeds)
            latencies[size] = []
            for _ in tqdm(range(max(5, requests // size)), desc=f"in-process batch of {size}", leave=False):
                start = time.perf_counter()
                model.predict_with_routing(batch, seeds=seeds)
                latencies[size].append(time.perf_counter() - start)
    return latencies


def ceiling(preset: str, scaling: dict[int, list[float]]) -> list[str]:
    """What the model's own batch costs allow: n clients in one batch at best take cost(n)/cost(1) of a
    single call's p50 and give n*cost(1)/cost(n) its throughput."""
    one = float(np.median(scaling[1])) if 1 in scaling else None
    lines = []
    for size, latencies in scaling.items():
        if one is None or size == 1:
            continue
        cost = float(np.median(latencies)) / one
        lines.append(
            f"{preset}: in-process, a batch of {size} costs {cost:.2f}x a batch of 1: the best {size} "
            f"clients can get is p50 {cost:.2f}x and throughput {size / cost:.2f}x"
        )
    return lines


def p50_ms(samples: list[float]) -> float:
    return float(np.median(samples) * 1e3)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=200, help="Answers per configuration.")
    parser.add_argument(
        "--presets", default="tiny,small", help="Comma-separated presets (tiny, small, paper)."
    )
    parser.add_argument("--obs", default="state", choices=sorted(SCHEMAS))
    parser.add_argument("--clients", default="1,8,32", help="Comma-separated numbers of concurrent robots.")
    parser.add_argument("--threads", type=int, default=1, help="torch threads in client and server.")
    parser.add_argument(
        "--rounds", type=int, default=3, help="Rounds of the concurrent rows; ratios are per-round medians."
    )
    parser.add_argument(
        "--window-ms",
        default=None,
        help="CLARE_ACT_BATCH_WINDOW_MS of the batched server (default: its own).",
    )
    parser.add_argument("--json-out", type=Path, default=None, help="Also write the results here.")
    args = parser.parse_args()
    presets = args.presets.split(",")
    counts = [int(c) for c in args.clients.split(",")]

    from clare.continual import load_version
    from service.core.config import Settings
    from service.serving.observations import Observation
    from service.store import LocalStore, materialize

    torch.set_num_threads(args.threads)
    schema = SCHEMAS[args.obs]
    load_before = load()
    results: dict[str, dict[str, float]] = {}
    verdicts: list[str] = []
    with tempfile.TemporaryDirectory(prefix="clare-bench-") as scratch:
        data_dir = Path(scratch) / "clare"
        admin, robot = registry_with_keys(data_dir)
        settings = Settings(data_dir=data_dir)
        ports = {"batched": free_port(), "unbatched": free_port()}
        window = {"act_batch_window_ms": args.window_ms} if args.window_ms is not None else {}
        servers = {"batched": start_server(data_dir, ports["batched"], args.threads, **window)}
        servers["unbatched"] = start_server(data_dir, ports["unbatched"], args.threads, act_max_batch="1")
        try:
            bases = {name: f"http://127.0.0.1:{port}" for name, port in ports.items()}
            obs = observation(schema, np.random.default_rng(0))
            body, _ = encode(obs, "msgpack")
            json_body, json_type = encode(obs, "json")
            rng = np.random.default_rng(1)
            fleet = [encode(observation(schema, rng), "msgpack", seed=i)[0] for i in range(max(counts))]
            for preset in presets:
                policy = f"bench-{preset}"
                created = httpx.post(
                    f"{bases['batched']}/v1/policies",
                    headers={"Authorization": f"Bearer {admin}"},
                    json={
                        "name": policy,
                        "feature_schema": schema.to_dict(),
                        "preset": preset,
                        "overrides": {"text_encoder": "hashed"},
                    },
                    timeout=300,
                )
                created.raise_for_status()
                model = load_version(
                    materialize(
                        LocalStore(settings.artifact_root),
                        created.json()["base_artifact"],
                        Path(scratch) / policy,
                    ),
                    [],
                )
                images = {cam: obs[schema.image_key(cam)] for cam in schema.camera_names}
                batch = Observation(obs["observation.state"], "push the puck past the wall", images).batch(
                    schema
                )

                scaling = batch_scaling(model, schema, counts, args.requests)
                for size, latencies in scaling.items():
                    results[f"{preset}: in-process batch of {size}"] = Run(
                        latencies, sum(latencies) / size, 0, [size]
                    ).row()
                openpi_frame, _ = encode(obs, "openpi")
                times = paired(
                    model, batch, bases["batched"], policy, robot, body, args.requests, openpi_frame
                )
                results[f"{preset}: in-process predict_with_routing"] = Run(
                    times["local"], sum(times["local"]), 0, [1]
                ).row()
                http_overhead = float(np.median(np.subtract(times["http"], times["local"])) * 1e3)
                ws_overhead = float(np.median(np.subtract(times["websocket"], times["local_ws"])) * 1e3)
                openpi_overhead = float(np.median(np.subtract(times["openpi"], times["local_openpi"])) * 1e3)
                httpx_overhead = float(np.median(np.subtract(times["httpx"], times["local_httpx"])) * 1e3)
                in_server = p50_ms(np.subtract(times["server_total"], times["server_inf"]).tolist())
                # decode_ms runs from the route's first line: the body, the thread hop and decoding
                to_model = p50_ms(times["server_decode"])
                after_model = p50_ms(
                    np.subtract(
                        np.subtract(times["server_total"], times["server_inf"]), times["server_decode"]
                    ).tolist()
                )
                json_run = concurrent(
                    bases["batched"], policy, robot, "http", [json_body], json_type, args.requests, 1
                )
                results[f"{preset}: HTTP json, 1 client"] = json_run.row()
                runs: dict[tuple[str, str, int], list[Run]] = {}
                for _ in range(args.rounds):  # every row once per round, so load drift hits all alike
                    for server, transport in (
                        ("batched", "http"),
                        ("batched", "websocket"),
                        ("unbatched", "http"),
                    ):
                        for clients in counts:
                            if server == "unbatched" and clients == max(counts) and len(counts) > 2:
                                continue  # the old behaviour needs no 32-client row to be understood
                            requests = max(args.requests // args.rounds, 4 * clients)
                            run = concurrent(
                                bases[server], policy, robot, transport, fleet, MSGPACK, requests, clients
                            )
                            runs.setdefault((server, transport, clients), []).append(run)
                for (server, transport, clients), rounds in runs.items():
                    label = f"{preset}: {transport} msgpack, {clients} clients"
                    results[label + (", batching off" if server == "unbatched" else "")] = merged(
                        rounds
                    ).row()
                verdicts += summarise(
                    preset,
                    runs,
                    counts,
                    (http_overhead, httpx_overhead, ws_overhead, openpi_overhead),
                    (in_server, to_model, after_model),
                    args.obs,
                )
                verdicts += ceiling(preset, scaling)
                results[f"{preset}: overhead"] = {
                    "http_msgpack_p50_ms": http_overhead,
                    "httpx_msgpack_p50_ms": httpx_overhead,
                    "websocket_p50_ms": ws_overhead,
                    "openpi_websocket_p50_ms": openpi_overhead,
                    "in_server_p50_ms": in_server,
                    "in_server_before_model_p50_ms": to_model,
                    "in_server_after_model_p50_ms": after_model,
                }
        finally:
            for process in servers.values():
                process.terminate()
                process.wait(timeout=30)

    print(
        f"\nact latency: presets={args.presets}, obs={args.obs}, >= {args.requests} answers per row, "
        f"torch threads={args.threads} (client and server)\n"
        f"before: {load_before}; after: {load()}"
    )
    print(f"{'configuration':52s} {'p50 ms':>8s} {'p99 ms':>8s} {'req/s':>8s} {'batch':>6s} {'errors':>6s}")
    for label, values in results.items():
        if "p50_ms" in values:
            print(
                f"{label:52s} {values['p50_ms']:8.2f} {values['p99_ms']:8.2f} "
                f"{values['throughput_per_s']:8.1f} {values['mean_batch']:6.1f} {values['errors']:6.0f}"
            )
    for line in verdicts:
        print(line)
    if args.json_out:
        args.json_out.write_text(
            json.dumps({"results": results, "verdicts": verdicts, "load": load()}, indent=2)
        )
    return 0


def summarise(
    preset: str,
    runs: dict[tuple[str, str, int], list[Run]],
    counts: list[int],
    overheads: tuple[float, float, float, float],
    in_server: tuple[float, float, float],
    obs: str,
) -> list[str]:
    """The issue's ratios for one preset (medians over rounds), each with its target and verdict."""
    lines = []
    one = runs.get(("batched", "http", 1))
    for clients in counts:
        run = runs.get(("batched", "http", clients))
        if one is None or run is None or clients == 1:
            continue
        p50, throughput, spread = ratios(run, one)
        line = (
            f"{preset}: {clients} clients vs 1 (HTTP msgpack): p50 {p50:.2f}x, throughput {throughput:.2f}x"
        )
        if clients == 8:
            met = p50 <= TARGET_P50_RATIO and throughput >= TARGET_THROUGHPUT_RATIO
            line += (
                f"; target p50 <= {TARGET_P50_RATIO}x and throughput >= {TARGET_THROUGHPUT_RATIO}x: "
                f"{'MET' if met else 'MISSED'}"
            )
        whole = merged(run)
        line += f"; errors {whole.errors}, p99 {whole.row()['p99_ms']:.1f} ms ({spread})"
        lines.append(line)
        for server, transport, what in (
            ("batched", "websocket", "websocket"),
            ("unbatched", "http", "batching off"),
        ):
            other, other_one = runs.get((server, transport, clients)), runs.get((server, transport, 1))
            if other is not None and other_one is not None:
                p50, throughput, spread = ratios(other, other_one)
                lines.append(
                    f"{preset}: {what}, {clients} clients vs 1: p50 {p50:.2f}x, throughput {throughput:.2f}x "
                    f"({spread})"
                )
    http_overhead, httpx_overhead, ws_overhead, openpi_overhead = overheads
    in_server_ms, before_model, after_model = in_server
    met = http_overhead < TARGET_OVERHEAD_MS
    lines.append(
        f"{preset}: p50 overhead over in-process predict_with_routing (median of paired differences, "
        "1 client): "
        f"HTTP msgpack {http_overhead:.2f} ms ({'MET' if met else 'MISSED'} < {TARGET_OVERHEAD_MS} ms for "
        f"{obs} observations on a quiet machine), the same POSTs through httpx {httpx_overhead:.2f} ms, "
        f"websocket {ws_overhead:.2f} ms, openpi websocket {openpi_overhead:.2f} ms; inside the server "
        f"(total_ms - inference_ms) {in_server_ms:.2f} ms: {before_model:.2f} ms from the route's first "
        f"line to the model (the body, the thread hop, decoding), {after_model:.2f} ms after it"
    )
    return lines


if __name__ == "__main__":
    sys.exit(main())
