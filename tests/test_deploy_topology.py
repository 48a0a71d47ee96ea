"""The production layout of docker/compose.yaml, run as processes on this machine: PostgreSQL, Redis
and an S3 server (moto) stand in for the postgres, redis and minio containers, and every clare
service runs its compose command with its compose environment: the one-shot ``clare db upgrade``,
two API processes and two workers with their queues, and the proxy, Debian's nginx with
docker/nginx.conf, in front of the two APIs. Act, an upload, the act and openpi websockets and HTTPS
go through the proxy, which balances them over both APIs, refuses oversized headers and bodies, cuts
a client that sends its header a byte a second or stalls its body, and logs no key. A dataset
uploaded through the proxy is trained by whichever worker takes it, both API processes serve the new
version after the hot swap, the evaluation goes to the worker that consumes evaluations, and every
health check answers."""

from __future__ import annotations

import os
import re
import signal
import socket
import ssl
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect as websocket_connect

from clare.data import FeatureSchema
from clare_client import msgpack_numpy
from tests.deploy_support import (
    NGINX,
    PROXY,
    PROXY_PORT,
    STAND_INS,
    ServiceProcess,
    clare_services,
    load_compose,
    localize,
    localize_proxy,
    read_dotenv,
)
from tests.test_openpi import _openpi_pack, _openpi_unpack
from tests.test_service_support import TINY, episodes, hdf5_file
from tests.test_store import _s3_client, moto_endpoint  # noqa: F401  (fixture)
from tests.test_worker_support import QUICK, wait_for

# A Meta-World observation (39 state values, 4 actions), so the evaluation can roll it out.
SAWYER = FeatureSchema(state_dim=39, action_dim=4)
START_TIMEOUT_S = 180
STAGE_TIMEOUT_S = 180
STOP_TIMEOUT_S = 60
# docker/nginx.conf's client_header_timeout and client_body_timeout.
CLIENT_TIMEOUT_S = 10


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class Topology:
    """The processes of the layout; ``close`` stops every one it started, whatever happened."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.processes: dict[str, subprocess.Popen[bytes]] = {}
        self.ran: dict[str, ServiceProcess] = {}

    def log(self, name: str) -> Path:
        return self.root / f"{name}.log"

    def run_once(self, service: ServiceProcess, *arguments: str, timeout_s: float = 180) -> str:
        """The service's one-shot command, or with ``arguments`` the clare command with those
        arguments in the service's container (``docker compose exec SERVICE clare ARGUMENTS``)."""
        argv = [service.argv[0], *arguments] if arguments else service.argv
        done = subprocess.run(argv, env=service.env, capture_output=True, text=True, timeout=timeout_s)
        assert done.returncode == 0, f"{service.name}: {done.stdout}\n{done.stderr}"
        if not arguments:
            self.ran[service.name] = service
        return done.stdout

    def start(self, service: ServiceProcess) -> None:
        self.spawn(service.name, service.argv, service.env)
        self.ran[service.name] = service

    def spawn(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> None:
        with self.log(name).open("wb") as log:
            self.processes[name] = subprocess.Popen(
                argv, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )

    def healthy(self, name: str, healthcheck: list[str]) -> bool:
        """The compose health check of ``name`` (``CMD`` form), run against its process."""
        process = self.processes[name]
        assert process.poll() is None, f"{name} exited with {process.returncode}:\n{self.tail(name)}"
        assert healthcheck[0] == "CMD" and healthcheck[1] == "clare", healthcheck
        service = self.ran[name]
        argv = [service.argv[0], *healthcheck[2:], "--pid", str(process.pid)]
        return subprocess.run(argv, env=service.env, capture_output=True, timeout=60).returncode == 0

    def tail(self, name: str) -> str:
        path = self.log(name)
        return path.read_text(errors="replace")[-3000:] if path.exists() else ""

    def close(self) -> None:
        for process in self.processes.values():
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGTERM)
        for process in self.processes.values():
            try:
                process.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()


@pytest.fixture
def servers(postgres_url: str, redis_url: str, moto_endpoint: str) -> Iterator[dict[str, str]]:  # noqa: F811
    """The stand-ins of the compose file's postgres, redis and minio (with the bucket minio-init makes)."""
    _s3_client(moto_endpoint).create_bucket(Bucket=read_dotenv()["CLARE_S3_BUCKET"])
    yield {"postgres": postgres_url, "redis": redis_url, "minio": moto_endpoint}


def _cut_after(port: int, opening: bytes, trickle: bool) -> float:
    """Seconds until the proxy closes a connection that sends ``opening`` and then either a byte a
    second (``trickle``: a header that never ends) or nothing more (a stalled body)."""
    began = time.monotonic()
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.sendall(opening)
        sock.settimeout(1.0)
        while time.monotonic() - began < 6 * CLIENT_TIMEOUT_S:
            try:
                if sock.recv(65536) == b"":
                    return time.monotonic() - began
            except TimeoutError:
                pass
            except OSError:
                return time.monotonic() - began
            if trickle:
                try:
                    sock.sendall(b"a")
                except OSError:
                    return time.monotonic() - began
    return float("inf")


def _slow_clients(port: int, results: dict[str, float]) -> list[threading.Thread]:
    """The two slow clients, each on its thread, their times written to ``results``."""
    header = b"GET /healthz HTTP/1.1\r\nHost: clare\r\nX-Slow: "
    body = b"POST /v1/policies/arm-a/act HTTP/1.1\r\nHost: clare\r\nContent-Length: 1000\r\n\r\n{"
    threads = [
        threading.Thread(target=lambda: results.update(header=_cut_after(port, header, trickle=True))),
        threading.Thread(target=lambda: results.update(body=_cut_after(port, body, trickle=False))),
    ]
    for thread in threads:
        thread.start()
    return threads


def _act_socket(port: int, key: str, policy: str) -> int:
    """One act frame over the act websocket through the proxy; the version that answered."""
    url = f"ws://127.0.0.1:{port}/v1/policies/{policy}/act/ws"
    with websocket_connect(url, additional_headers={"Authorization": f"Bearer {key}"}) as ws:
        metadata = msgpack_numpy.unpackb(ws.recv(timeout=60))
        assert metadata["policy"] == policy, metadata
        state = np.zeros(SAWYER.state_dim, np.float32)
        ws.send(
            msgpack_numpy.packb({"observation": {"observation.state": state}, "task": "reach", "seed": 1})
        )
        reply = msgpack_numpy.unpackb(ws.recv(timeout=60))
    assert np.asarray(reply["actions"]).shape[-1] == SAWYER.action_dim, reply
    return int(reply["model_version"])


def _openpi_socket(port: int, key: str, policy: str) -> int:
    """One observation over openpi's websocket protocol through the proxy; the actions' width."""
    url = f"ws://127.0.0.1:{port}/v1/policies/{policy}/openpi"
    with websocket_connect(url, additional_headers={"Authorization": f"Api-Key {key}"}) as ws:
        ws.recv(timeout=60)  # the metadata frame
        state = np.zeros(SAWYER.state_dim, np.float32)
        ws.send(_openpi_pack({"observation/state": state, "prompt": "reach"}))
        reply = _openpi_unpack(ws.recv(timeout=60))
    return int(np.asarray(reply["actions"]).shape[-1])


def _client(url: str, key: str) -> httpx.Client:
    return httpx.Client(base_url=url, headers={"Authorization": f"Bearer {key}"}, timeout=120)


def _upload(api: httpx.Client, policy: str, task: str, seed: int, directory: Path) -> int:
    directory.mkdir(parents=True)
    path = hdf5_file(episodes(SAWYER, count=2, length=20, task=task, seed=seed), directory)
    with path.open("rb") as handle:
        response = api.post(f"/v1/policies/{policy}/datasets", files={"file": ("demos.hdf5", handle)})
    assert response.status_code == 201, response.text
    return int(response.json()["id"])


def _act_version(api: httpx.Client, policy: str) -> int:
    body = {"observation": {"observation.state": [0.0] * SAWYER.state_dim}, "task": "reach", "seed": 1}
    response = api.post(f"/v1/policies/{policy}/act", json=body)
    assert response.status_code == 200, response.text
    return int(response.json()["model_version"])


def _received(topology: Topology, worker: str, task: str) -> int:
    """How many ``task`` messages ``worker`` took, by Celery's "Task NAME[id] received" log lines."""
    text = topology.log(worker).read_text(errors="replace")
    return len(re.findall(rf"Task {re.escape(task)}\[[0-9a-f-]+\] received", text))


@pytest.mark.postgres
@pytest.mark.redis
@pytest.mark.celery
@pytest.mark.sim
@pytest.mark.slow
def test_the_compose_layout_runs_as_processes(servers: dict[str, str], tmp_path: Path) -> None:
    from tests.conftest import require

    require(NGINX is not None, "nginx is not installed (Debian's nginx package; .ci/run installs it)")
    began = time.monotonic()
    compose, dotenv = load_compose(), read_dotenv()
    services = clare_services(compose)
    ports = {name: _free_port() for name, s in services.items() if "serve" in s["command"]}
    plan = {
        name: localize(name, service, dotenv, servers, tmp_path / name, ports.get(name))
        for name, service in services.items()
    }
    for process in plan.values():
        process.env["OMP_NUM_THREADS"] = "1"  # a small shared CI machine; containers use their cores
    apis = sorted(name for name in plan if name in ports)
    workers = sorted(name for name, s in services.items() if s["command"][1] == "worker")
    assert len(apis) == 2 and len(workers) == 2, (apis, workers)
    queues = {
        name: services[name]["command"][services[name]["command"].index("--queues") + 1] for name in workers
    }
    (evaluator,) = [name for name in workers if "evaluations" in queues[name].split(",")]

    with ExitStack() as stack:
        topology = Topology(tmp_path)
        stack.callback(topology.close)
        one_shots = [name for name, s in services.items() if s.get("restart") == "no"]
        assert one_shots == ["migrate"], one_shots
        topology.run_once(plan["migrate"])
        key = topology.run_once(plan[apis[0]], "keys", "create", "--role", "admin").strip().splitlines()[-1]
        for name in [*apis, *workers]:
            topology.start(plan[name])
        for name in [*apis, *workers]:
            test = services[name]["healthcheck"]["test"]
            wait_for(
                lambda n=name, t=test: topology.healthy(n, t),
                START_TIMEOUT_S,
                f"{name} healthy",
                topology.log(name),
            )

        # The proxy: Debian's nginx with docker/nginx.conf, in front of the two APIs' ports.
        proxy_port, tls_port = _free_port(), _free_port()
        proxy_dir = tmp_path / PROXY
        topology.spawn(PROXY, localize_proxy(proxy_dir, {a: ports[a] for a in apis}, proxy_port, tls_port))
        check = compose["services"][PROXY]["healthcheck"]["test"]
        assert check[0] == "CMD" and check[-1] == f"http://127.0.0.1:{PROXY_PORT}/healthz", check
        local_check = [*check[1:-1], f"http://127.0.0.1:{proxy_port}/healthz"]
        wait_for(
            lambda: subprocess.run(local_check, capture_output=True).returncode == 0,
            60,
            "the proxy healthy",
            topology.log(PROXY),
        )
        started = time.monotonic()
        slow: dict[str, float] = {}
        slow_threads = _slow_clients(proxy_port, slow)  # cut while the rest goes on

        via = stack.enter_context(_client(f"http://127.0.0.1:{proxy_port}", key))
        first = stack.enter_context(_client(f"http://127.0.0.1:{ports[apis[0]]}", key))
        second = stack.enter_context(_client(f"http://127.0.0.1:{ports[apis[1]]}", key))
        stages = {}
        for index, policy in enumerate(("arm-a", "arm-b")):
            body = {"name": policy, "feature_schema": SAWYER.to_dict(), "preset": "tiny", "overrides": TINY}
            assert via.post("/v1/policies", json=body).status_code == 201
            assert all(_act_version(via, policy) == 0 for _ in range(4))
            dataset = _upload(via, policy, "reach-v3", index, tmp_path / f"data-{policy}")
            response = via.post(
                f"/v1/policies/{policy}/stages", json={"dataset_id": dataset, "hyperparameters": QUICK}
            )
            assert response.status_code == 202, response.text
            stages[policy] = response.json()["index"]

        # Limits: a header beyond 16 KiB and a body beyond the API's limit stop at the proxy.
        assert via.get("/healthz", headers={"X-Big": "a" * (20 << 10)}).status_code in (400, 494)
        too_big = via.post("/v1/policies/arm-a/act", content=b"{" + b" " * (18 << 20) + b"}")
        assert too_big.status_code == 413 and too_big.json()["error"]["code"] == "body_too_large"
        # Query strings are not logged (a token in one stays out of the log).
        assert via.get("/healthz", params={"api_key": "secret-in-a-query"}).status_code == 200
        # HTTPS, with compose.tls.yaml's snippet and a certificate for 127.0.0.1.
        trust = ssl.create_default_context(cafile=str(proxy_dir / "certs" / "tls.crt"))
        tls = httpx.get(f"https://127.0.0.1:{tls_port}/healthz", verify=trust)
        assert tls.status_code == 200 and tls.json() == {"status": "ok"}

        def ready(policy: str) -> bool:
            row = first.get(f"/v1/policies/{policy}/stages/{stages[policy]}").json()
            assert row["status"] in ("queued", "running", "ready"), row
            return row["status"] == "ready"

        for policy in stages:
            wait_for(
                lambda p=policy: ready(p),
                STAGE_TIMEOUT_S,
                f"{policy} stage 1 ready",
                topology.log(workers[0]),
            )
        trained = {worker: _received(topology, worker, "clare.run_stage") for worker in workers}
        assert sum(trained.values()) >= len(stages), trained
        # Both API processes load version 1 from the store and swap it in; /metrics says so too.
        for api in (first, second):
            for policy in stages:
                wait_for(
                    lambda a=api, p=policy: _act_version(a, p) == 1, 30, f"{policy} v1 on {api.base_url}"
                )
            served = api.get("/metrics").text
            assert all(f'clare_model_version_served{{policy="{p}"}} 1.0' in served for p in stages), served
        # Then through the proxy, whichever API it picks, over HTTP and both websockets, version 1
        # answers (before both have swapped it in, a socket balanced to the other may get version 0).
        for policy in stages:
            wait_for(lambda p=policy: _act_version(via, p) == 1, 30, f"{policy} v1 through the proxy")
            assert _act_socket(proxy_port, key, policy) == 1
            assert _openpi_socket(proxy_port, key, policy) == SAWYER.action_dim

        # The evaluation goes to the evaluations queue: only its worker runs it.
        response = first.post("/v1/policies/arm-a/evaluations", json={"rollouts": 2, "max_steps": 12})
        assert response.status_code == 202, response.text
        job = f"/v1/policies/arm-a/evaluations/jobs/{response.json()['job_id']}"
        status = wait_for(
            lambda: (s := second.get(job).json())["status"] in ("done", "failed") and s,
            STAGE_TIMEOUT_S,
            "the evaluation",
            topology.log(evaluator),
        )
        assert status["status"] == "done", status
        # (>= 1: the shared test broker may hold another test's stray evaluation, run here harmlessly.)
        received = {w: _received(topology, w, "clare.evaluate") for w in workers}
        assert all((received[w] >= 1) == (w == evaluator) for w in workers), received
        # The slow clients were cut by the proxy's client timeouts, the API never waiting on them.
        for thread in slow_threads:
            thread.join(timeout=6 * CLIENT_TIMEOUT_S)
        assert CLIENT_TIMEOUT_S - 1 <= slow["header"] <= CLIENT_TIMEOUT_S + 5, slow
        assert CLIENT_TIMEOUT_S - 1 <= slow["body"] <= CLIENT_TIMEOUT_S + 5, slow
        # The proxy balanced over both APIs, and logged requests without a key or a query string.
        access = topology.log(PROXY).read_text(errors="replace")
        answered = set(re.findall(r"upstream=127\.0\.0\.1:(\d+)", access))
        assert answered == {str(ports[a]) for a in apis}, answered
        assert '"GET /v1/policies/arm-a/act/ws HTTP/1.1" 101' in access
        assert key not in access and "Bearer" not in access and "secret-in-a-query" not in access
        # Every clare service of compose.yaml ran here, with its compose command, and the proxy.
        clare = set(services)
        assert set(topology.ran) == clare
        assert all(topology.ran[name].compose_command == services[name]["command"] for name in services)
        assert set(compose["services"]) == clare | set(STAND_INS) | {PROXY}
        timing = f"topology: {started - began:.0f} s to healthy, {time.monotonic() - began:.0f} s in all"
        timing += f"; slow clients cut after {slow['header']:.1f} s (header), {slow['body']:.1f} s (body)"
        print(f"{timing}; run_stage received per worker {trained}")
    for process in topology.processes.values():
        assert process.returncode is not None
