"""docker/compose.yaml, docker/.env.example, docker/Dockerfile and .dockerignore say what
docs/deploy.md promises: the services of the production layout with health checks and start order,
named volumes, every setting from the one env file, workers by queue, and an image that runs as a
non-root user with no build tools. Without a container engine here, these are read, not run; the
clare services' commands are run by tests/test_deploy_topology.py."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from service.core.config import Settings
from service.jobs.queue import JOB_QUEUES
from tests.deploy_support import (
    API_PORT,
    COMPOSE,
    DOCKER,
    DOCKERFILE,
    ENV_EXAMPLE,
    NGINX_CONF,
    NGINX_TLS,
    PROXY,
    PROXY_PORT,
    PROXY_TLS_PORT,
    REPO,
    STAND_INS,
    clare_services,
    interpolate,
    load_compose,
    read_dotenv,
    upstream_servers,
    variables,
)

ONE_SHOTS = {"migrate", "minio-init"}


@pytest.fixture(scope="module")
def compose() -> dict:
    return load_compose()


def test_the_layout_has_its_services_and_every_one_is_run_or_stood_in_for(compose: dict) -> None:
    services = compose["services"]
    clare = clare_services(compose)
    assert set(services) == {"postgres", "redis", "minio", "minio-init", "migrate", "api-1", "api-2"} | {
        "worker-1",
        "worker-2",
        PROXY,
    }
    assert set(clare) == {"migrate", "api-1", "api-2", "worker-1", "worker-2"}
    # What the topology test does not run as it is (the clare services, and nginx for the proxy), it
    # replaces with a named stand-in.
    assert set(services) - set(clare) - {PROXY} == set(STAND_INS)
    commands = {name: service["command"] for name, service in clare.items()}
    assert commands["migrate"] == ["clare", "db", "upgrade"]
    for api in ("api-1", "api-2"):
        assert commands[api][:2] == ["clare", "serve"] and "--port" in commands[api]
        assert "--dev-no-auth" not in commands[api]


def test_workers_split_the_queues_so_every_kind_of_job_has_a_consumer(compose: dict) -> None:
    workers = {n: s["command"] for n, s in clare_services(compose).items() if s["command"][1] == "worker"}
    assert len(workers) == 2
    queues = {
        name: set(command[command.index("--queues") + 1].split(",")) for name, command in workers.items()
    }
    assert set().union(*queues.values()) == set(JOB_QUEUES)
    # Stages can go to either worker; evaluations only to the CPU one, pre-training only to the GPU one.
    assert all("stages" in names for names in queues.values())
    devices = {name: command[command.index("--device") + 1] for name, command in workers.items()}
    assert devices == {"worker-1": "auto", "worker-2": "cpu"}
    assert queues["worker-2"] >= {"evaluations"} and "evaluations" not in queues["worker-1"]
    names = [command[command.index("--hostname") + 1] for command in workers.values()]
    assert len(set(names)) == len(names), "two workers on one host need distinct Celery node names"


def test_every_long_running_service_has_a_health_check_and_starts_after_what_it_needs(compose: dict) -> None:
    services = compose["services"]
    for name, service in services.items():
        if name in ONE_SHOTS:
            assert service["restart"] == "no"
            continue
        check = service["healthcheck"]
        assert check["test"][0] in ("CMD", "CMD-SHELL") and not check.get("disable"), name
        assert service["restart"] == "unless-stopped", name
    for name in ("api-1", "api-2", "worker-1", "worker-2"):
        assert services[name]["healthcheck"]["test"] == ["CMD", "clare", "healthcheck"]
        assert services[name]["depends_on"] == {
            "migrate": {"condition": "service_completed_successfully"},
            "minio-init": {"condition": "service_completed_successfully"},
            "redis": {"condition": "service_healthy"},
        }
    assert services["migrate"]["depends_on"] == {"postgres": {"condition": "service_healthy"}}
    assert services["minio-init"]["depends_on"] == {"minio": {"condition": "service_healthy"}}


def test_state_lives_in_named_volumes(compose: dict) -> None:
    declared = set(compose["volumes"])
    used = set()
    for service in compose["services"].values():
        for mount in service.get("volumes", []):
            source, _, target = mount.partition(":")
            assert source in declared, f"{mount}: not a named volume"
            used.add(source)
    assert used == declared
    mounts = {n: s["volumes"][0].split(":")[1] for n, s in compose["services"].items() if "volumes" in s}
    assert mounts["postgres"] == "/var/lib/postgresql/data" and mounts["redis"] == "/data"
    assert "--appendonly" in compose["services"]["redis"]["command"]  # queued stages survive a restart


def test_every_setting_comes_from_the_one_env_file(compose: dict) -> None:
    text = COMPOSE.read_text()
    example = read_dotenv()
    assert variables(text) <= set(example), f"not in .env.example: {sorted(variables(text) - set(example))}"
    for name, service in clare_services(compose).items():
        assert service["env_file"] == ".env", name
        env = service["environment"]
        assert env["AWS_SECRET_ACCESS_KEY"] == example["MINIO_ROOT_PASSWORD"]
        assert example["POSTGRES_PASSWORD"] in env["CLARE_DATABASE_URL"]
    # No secret is written into compose.yaml itself.
    for secret in ("POSTGRES_PASSWORD", "MINIO_ROOT_PASSWORD"):
        assert example[secret] not in text
    with pytest.raises(KeyError, match="POSTGRES_PASSWORD"):
        interpolate(yaml.safe_load(text), {k: v for k, v in example.items() if k != "POSTGRES_PASSWORD"})
    assert "docker/.env" in (REPO / ".gitignore").read_text().split()  # the real one, with secrets


def test_the_gpu_override_gives_the_training_worker_the_gpus() -> None:
    override = yaml.safe_load((DOCKER / "compose.gpu.yaml").read_text())
    (device,) = override["services"]["worker-1"]["deploy"]["resources"]["reservations"]["devices"]
    assert device["capabilities"] == ["gpu"] and device["driver"] == "nvidia"
    assert set(override["services"]) == {"worker-1"}


def _stages(dockerfile: str) -> list[tuple[str, list[str]]]:
    """(stage name, its instruction lines) of a Dockerfile, continuation lines joined."""
    joined = re.sub(r"\\\n", " ", dockerfile)
    stages: list[tuple[str, list[str]]] = []
    for line in joined.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.upper().startswith("FROM "):
            stages.append((line.split()[-1], []))
        elif stages:
            stages[-1][1].append(line)
    return stages


def test_the_image_is_multi_stage_non_root_with_a_health_check_and_no_build_tools() -> None:
    text = DOCKERFILE.read_text()
    stages = _stages(text)
    assert [name for name, _ in stages] == ["build", "runtime"]
    build, runtime = (lines for _, lines in stages)
    assert any("build-essential" in line for line in build)
    assert not any(re.search(r"build-essential|gcc|g\+\+|\bmake\b", line) for line in runtime)
    # routing's native kernel is built in the build stage, where the runtime looks for it
    built = [line for line in build if "native.kernel()" in line]
    assert built and "CLARE_NATIVE_DIR=/opt/clare/native CLARE_NATIVE_MARCH=x86-64-v3" in built[0]
    env = " ".join(line for line in runtime if line.startswith("ENV "))
    assert "CLARE_NATIVE_DIR=/opt/clare/native" in env and "CLARE_NATIVE_MARCH=x86-64-v3" in env
    users = [line.split()[1] for line in runtime if line.startswith("USER ")]
    assert users and users[-1] not in ("root", "0")
    assert any(line.startswith("HEALTHCHECK") and '"clare", "healthcheck"' in line for line in runtime)
    # CPU torch unless the build argument names another index (a CUDA build for GPU workers).
    assert re.search(r"ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu", text)
    assert any('--index-url "${TORCH_INDEX_URL}"' in line for line in build)
    # Or from a directory of wheels mounted into the build (docker/build_image.sh: this machine's).
    assert re.search(r"^ARG TORCH_WHEELS=$", text, re.MULTILINE)
    assert any('--find-links "${TORCH_WHEELS}" "torch==${TORCH_VERSION}"' in line for line in build)
    # Every path the build copies is in the build context (.dockerignore keeps it out otherwise).
    ignored = [line.strip() for line in (REPO / ".dockerignore").read_text().splitlines()]
    for line in build:
        if line.startswith("COPY ") and "--from" not in line:
            for source in line.split()[1:-1]:
                assert (REPO / source).exists() and source not in ignored, source
    assert {".git", ".venv", "tests", ".clare"} <= set(ignored)


def test_env_example_is_only_settings() -> None:
    for line in ENV_EXAMPLE.read_text().splitlines():
        assert not line.strip() or line.startswith("#") or re.fullmatch(r"[A-Z][A-Z0-9_]*=\S*", line), line


def test_the_health_check_probes_the_role_the_process_runs(settings: Settings) -> None:
    """A process whose command line says ``serve`` is unhealthy until its port answers /readyz; a
    process that is neither API nor worker (the one-shot migration) has nothing to probe."""
    import socket
    import subprocess
    import sys

    from clare_cli.healthcheck import node_name, option, role_of

    assert option(["clare", "serve", "--port=9000"], "--port") == "9000"
    assert option(["clare", "serve", "--port", "9001"], "--port") == "9001"
    assert role_of(["/opt/clare/bin/clare", "worker", "--queues", "stages"]) == "worker"
    assert node_name(["clare", "worker", "--hostname", "train@%h"]) == f"train@{socket.gethostname()}"
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    clare = [str(Path(sys.executable).parent / "clare"), "healthcheck", "--timeout", "2"]
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    for arguments, healthy in ((["serve", "--port", str(port)], False), (["db", "upgrade"], True)):
        process = subprocess.Popen([*sleeper, *arguments])
        try:
            done = subprocess.run(
                [*clare, "--pid", str(process.pid)], capture_output=True, text=True, timeout=60
            )
        finally:
            process.kill()
            process.wait()
        assert (done.returncode == 0) == healthy, done.stderr
        if not healthy:
            assert "unhealthy: ConnectError" in done.stderr


def test_the_deploy_guide_names_exactly_the_metrics_the_api_exports(settings: Settings) -> None:
    """Alerts written against a metric that does not exist never fire: docs/deploy.md's names are
    the ones an API process's /metrics serves, and it names every one."""
    from tests.test_service_support import make_api

    for api in make_api(settings):
        response = api.request("GET", "/metrics", role="viewer")
        assert response.status_code == 200
        exported = set(re.findall(r"^# TYPE (clare_[a-z_]+) ", response.text, flags=re.MULTILINE))
    guide = (REPO / "docs" / "deploy.md").read_text()
    named = set(re.findall(r"\bclare_[a-z_]+", guide))
    named = {name.removesuffix("_bucket").removesuffix("_count").removesuffix("_sum") for name in named}
    assert exported and named == exported


def test_the_broker_stack_is_pinned_to_the_versions_the_fault_tests_ran() -> None:
    """celery, kombu and redis-py are pinned exactly, and to what is installed (what the broker fault
    tests in tests/test_fault_injection.py run against): a release changes reconnect behaviour."""
    import tomllib
    from importlib.metadata import version

    dependencies = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    pins = dict(
        spec.split("==", 1) for spec in dependencies if spec.split("==")[0] in ("celery", "kombu", "redis")
    )
    assert pins == {name: version(name) for name in ("celery", "kombu", "redis")}


def test_only_the_proxy_publishes_the_api_and_it_fronts_every_api_process(compose: dict) -> None:
    """The APIs are reached through nginx alone: it is built from Debian's package with
    docker/nginx.conf, its upstream is exactly the API services at their port, and the ports it
    listens on are the ones compose publishes and compose.tls.yaml adds."""
    services = compose["services"]
    apis = [name for name, s in clare_services(compose).items() if s["command"][1] == "serve"]
    assert apis and not any("ports" in services[name] for name in apis)
    proxy = services[PROXY]
    assert proxy["build"]["dockerfile"] == "docker/Dockerfile.proxy"
    assert [p.split(":")[-1] for p in proxy["ports"]] == [str(PROXY_PORT)]
    assert proxy["depends_on"] == {name: {"condition": "service_started"} for name in apis}
    conf = NGINX_CONF.read_text()
    assert upstream_servers(conf) == [f"{name}:{API_PORT}" for name in apis]
    assert all(f"--port {API_PORT}" in " ".join(services[name]["command"]) for name in apis)
    assert f"listen {PROXY_PORT};" in conf and "include clare-tls/*.conf;" in conf
    assert f"listen {PROXY_TLS_PORT} ssl;" in NGINX_TLS.read_text()
    tls = yaml.safe_load((DOCKER / "compose.tls.yaml").read_text())["services"]
    assert set(tls) == {PROXY} and tls[PROXY]["ports"][0].endswith(f":{PROXY_TLS_PORT}")
    assert "./nginx-tls.conf:/etc/nginx/clare-tls/tls.conf:ro" in tls[PROXY]["volumes"]
    # The image: Debian's nginx package, this configuration, the prefix that holds temp/.
    proxy_file = (DOCKER / "Dockerfile.proxy").read_text()
    assert "apt-get install" in proxy_file and " nginx " in proxy_file
    assert "COPY docker/nginx.conf /etc/nginx/nginx.conf" in proxy_file
    assert "mkdir -p /var/lib/nginx/temp" in proxy_file and '"-p", "/var/lib/nginx/"' in proxy_file
    # Access logs: no query string ($request, $args, $request_uri) and no header but the user agent.
    (log_format,) = re.findall(r"log_format clare (.*?);", conf, re.DOTALL)
    assert not re.search(r"\$(request|args|request_uri|query_string|http_authorization)\b", log_format)
    assert "$uri" in log_format
