"""The production layout of docker/compose.yaml, run as processes on this machine: PostgreSQL, Redis
and an S3 server (moto) stand in for the postgres, redis and minio containers, and every clare
service runs its compose command with its compose environment: the one-shot ``clare db upgrade``,
two API processes and two workers with their queues. A dataset uploaded through one API process is
trained by whichever worker takes it, both API processes serve the new version after the hot swap,
the evaluation goes to the worker that consumes evaluations, and every health check answers."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import httpx
import pytest

from clare.data import FeatureSchema
from tests.deploy_support import (
    STAND_INS,
    ServiceProcess,
    clare_services,
    load_compose,
    localize,
    read_dotenv,
)
from tests.test_service_support import TINY, episodes, hdf5_file
from tests.test_store import _s3_client, moto_endpoint  # noqa: F401  (fixture)
from tests.test_worker_support import QUICK, wait_for

# A Meta-World observation (39 state values, 4 actions), so the evaluation can roll it out.
SAWYER = FeatureSchema(state_dim=39, action_dim=4)
START_TIMEOUT_S = 180
STAGE_TIMEOUT_S = 180
STOP_TIMEOUT_S = 60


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
        with self.log(service.name).open("wb") as log:
            self.processes[service.name] = subprocess.Popen(
                service.argv, env=service.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )
        self.ran[service.name] = service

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
        started = time.monotonic()

        first = stack.enter_context(_client(f"http://127.0.0.1:{ports[apis[0]]}", key))
        second = stack.enter_context(_client(f"http://127.0.0.1:{ports[apis[1]]}", key))
        stages = {}
        for index, policy in enumerate(("arm-a", "arm-b")):
            body = {"name": policy, "feature_schema": SAWYER.to_dict(), "preset": "tiny", "overrides": TINY}
            assert first.post("/v1/policies", json=body).status_code == 201
            assert _act_version(second, policy) == 0
            dataset = _upload(first, policy, "reach-v3", index, tmp_path / f"data-{policy}")
            response = second.post(
                f"/v1/policies/{policy}/stages", json={"dataset_id": dataset, "hyperparameters": QUICK}
            )
            assert response.status_code == 202, response.text
            stages[policy] = response.json()["index"]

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
        # Every clare service of compose.yaml ran here, with its compose command.
        assert set(topology.ran) == set(services)
        assert all(topology.ran[name].compose_command == services[name]["command"] for name in services)
        assert set(compose["services"]) == set(services) | set(STAND_INS)
        timing = f"topology: {started - began:.0f} s to healthy, {time.monotonic() - began:.0f} s in all"
        print(f"{timing}; run_stage received per worker {trained}")
    for process in topology.processes.values():
        assert process.returncode is not None
