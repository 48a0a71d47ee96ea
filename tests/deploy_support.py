"""Reading docker/compose.yaml and docker/.env.example as Docker Compose does, and turning a clare
service of the file into the process the production-topology test starts.

Holds helpers only; tests/test_deploy_files.py checks the files, tests/test_deploy_topology.py runs
the layout."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import yaml

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
COMPOSE = DOCKER / "compose.yaml"
ENV_EXAMPLE = DOCKER / ".env.example"
DOCKERFILE = DOCKER / "Dockerfile"
NGINX_CONF = DOCKER / "nginx.conf"
NGINX_TLS = DOCKER / "nginx-tls.conf"
# Debian's nginx package (.ci/run installs it), which the proxy image installs too.
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
PROXY = "proxy"
# The ports nginx.conf and nginx-tls.conf listen on in the proxy container, and the APIs' port.
PROXY_PORT, PROXY_TLS_PORT, API_PORT = 8080, 8443, 8000

# The compose services the test does not run as they are, and what stands in for each: the servers of
# the test machine (CI's PostgreSQL and Redis, moto's S3 server) and the bucket moto gets from boto3.
STAND_INS = {
    "postgres": "the PostgreSQL server of CLARE_TEST_POSTGRES_URL, a fresh database",
    "redis": "the Redis server of CLARE_TEST_REDIS_URL",
    "minio": "moto's S3 server (moto.server.ThreadedMotoServer)",
    "minio-init": "the bucket created on moto with boto3's create_bucket",
}
# Where a clare process finds another compose service: the variable, and the service it names.
ADDRESSES = {
    "CLARE_DATABASE_URL": "postgres",
    "CLARE_BROKER_URL": "redis",
    "CLARE_RESULT_BACKEND": "redis",
    "CLARE_S3_ENDPOINT_URL": "minio",
}
# What a process needs from this machine that the image's ENV gives a container: nothing else of the
# test's own environment (no stray CLARE_* variable) reaches the services.
# PYTHONPATH: a checkout run without installing it (a git worktree beside the installed one).
HOST_ENVIRONMENT = (
    "PATH",
    "HOME",
    "LANG",
    "LC_ALL",
    "TMPDIR",
    "MUJOCO_GL",
    "PYOPENGL_PLATFORM",
    "PYTHONPATH",
)
_VARIABLE = re.compile(r"\$\$|\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?::-(?P<default>[^}]*))?\}")


def read_dotenv(path: Path = ENV_EXAMPLE) -> dict[str, str]:
    """``KEY=VALUE`` lines (comments and blank lines skipped), as Compose reads an env file."""
    values = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, _, value = line.partition("=")
            values[key.strip()] = value.strip()
    return values


def variables(text: str) -> set[str]:
    """Names of the ``${VAR}`` / ``${VAR:-default}`` references in ``text``."""
    return {match["name"] for match in _VARIABLE.finditer(text) if match["name"]}


def interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's interpolation of ``${VAR}``, ``${VAR:-default}`` and ``$$`` in every string of
    ``value``; an unset variable without a default is an error here (Compose would warn and use '')."""
    if isinstance(value, dict):
        return {key: interpolate(item, env) for key, item in value.items()}
    if isinstance(value, list):
        return [interpolate(item, env) for item in value]
    if not isinstance(value, str):
        return value

    def replace(match: re.Match[str]) -> str:
        if match.group(0) == "$$":
            return "$"
        name, default = match["name"], match["default"]
        if env.get(name):
            return env[name]
        if default is None:
            raise KeyError(f"{name} is used in compose.yaml but not set in {ENV_EXAMPLE.name}")
        return default

    return _VARIABLE.sub(replace, value)


def load_compose(env: dict[str, str] | None = None) -> dict[str, Any]:
    """compose.yaml with YAML anchors merged and variables taken from ``env`` (.env.example)."""
    return interpolate(yaml.safe_load(COMPOSE.read_text()), read_dotenv() if env is None else env)


def clare_services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The services that run the clare image (the ones built from docker/Dockerfile)."""
    return {
        name: service
        for name, service in compose["services"].items()
        if service.get("build", {}).get("dockerfile") == "docker/Dockerfile"
    }


def upstream_servers(conf: str) -> list[str]:
    """The ``server HOST:PORT`` lines of nginx.conf's upstream block."""
    return re.findall(r"^\s*server\s+(\S+:\d+)\b", conf, re.MULTILINE)


def _replace_once(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, f"expected {old!r} exactly once in the proxy configuration"
    return text.replace(old, new)


def localize_proxy(
    directory: Path, api_ports: dict[str, int], port: int, tls_port: int | None = None
) -> list[str]:
    """The nginx command that runs docker/nginx.conf here, as the proxy container would: the upstream
    servers moved from ``api-N:8000`` to the APIs' loopback ports, the listening port to ``port``, and
    with ``tls_port`` docker/nginx-tls.conf and a self-signed certificate for 127.0.0.1 where
    compose.tls.yaml mounts them (``clare-tls/`` and ``certs/``, beside nginx.conf)."""
    assert NGINX is not None
    conf = NGINX_CONF.read_text()
    for name, api_port in api_ports.items():
        conf = _replace_once(conf, f"server {name}:{API_PORT} ", f"server 127.0.0.1:{api_port} ")
    conf = _replace_once(conf, f"listen {PROXY_PORT};", f"listen 127.0.0.1:{port};")
    (directory / "clare-tls").mkdir(parents=True)
    (directory / "temp").mkdir()  # the image makes /var/lib/nginx/temp, its prefix's
    (directory / "nginx.conf").write_text(conf)
    if tls_port is not None:
        snippet = _replace_once(
            NGINX_TLS.read_text(), f"listen {PROXY_TLS_PORT} ssl;", f"listen 127.0.0.1:{tls_port} ssl;"
        )
        (directory / "clare-tls" / "tls.conf").write_text(snippet)
        (directory / "certs").mkdir()
        certs = directory / "certs"
        request = ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1"]
        request += ["-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost"]
        request += ["-keyout", str(certs / "tls.key"), "-out", str(certs / "tls.crt")]
        subprocess.run(request, check=True, capture_output=True)
    # The image's compiled-in paths point at /var/lib/nginx and /run; here everything is the test's own.
    # A root master would hand its workers to "nobody", who cannot enter pytest's private directories.
    user = " user root;" if os.geteuid() == 0 else ""
    settings = f"daemon off; pid {directory / 'nginx.pid'}; error_log stderr notice;{user}"
    return [NGINX, "-p", f"{directory}/", "-c", str(directory / "nginx.conf"), "-g", settings]


@dataclass
class ServiceProcess:
    """How the topology test runs one clare service: the compose command with the listening address
    moved to this machine (containers have a network of their own), and the compose environment with
    the other services' addresses pointed at their stand-ins."""

    name: str
    compose_command: list[str]
    argv: list[str]
    env: dict[str, str]


def service_environment(service: dict[str, Any], dotenv: dict[str, str]) -> dict[str, str]:
    """What a container of ``service`` gets: its env_file (.env, here .env.example), then its
    ``environment``, which wins, as in Compose; on top of this machine's PATH and locale."""
    env = {key: os.environ[key] for key in HOST_ENVIRONMENT if key in os.environ}
    env.update(dotenv if service.get("env_file") else {})
    env.update({key: str(value) for key, value in (service.get("environment") or {}).items()})
    return env


def localize(
    name: str,
    service: dict[str, Any],
    dotenv: dict[str, str],
    servers: dict[str, str],
    data_dir: Path,
    port: int | None = None,
) -> ServiceProcess:
    """The process for compose service ``name``: ``servers`` maps postgres/redis/minio to the URLs of
    their stand-ins; ``port`` replaces an API's ``--host``/``--port`` (one machine, several APIs)."""
    command = [str(part) for part in service["command"]]
    assert command[0] == "clare", f"{name}: the image's entry point is the clare command, got {command}"
    argv = [str(Path(sys.executable).parent / "clare"), *command[1:]]
    if port is not None:
        argv = _replace_option(_replace_option(argv, "--host", "127.0.0.1"), "--port", str(port))
    env = service_environment(service, dotenv)
    for key, target in ADDRESSES.items():
        assert urlsplit(env[key]).hostname == target, f"{name}: {key}={env[key]} should name {target}"
        env[key] = servers[target]
    compose_hosts = set(STAND_INS) - {"minio-init"}
    for key, value in env.items():
        if key not in ADDRESSES and "://" in value:
            assert urlsplit(value).hostname not in compose_hosts, f"{name}: {key} names a compose service"
    # The image's own environment (docker/Dockerfile ENV), with this process's data directory.
    env.update(CLARE_DATA_DIR=str(data_dir), PYTHONUNBUFFERED="1")
    return ServiceProcess(name, command, argv, env)


def _replace_option(argv: list[str], option: str, value: str) -> list[str]:
    index = argv.index(option)
    return [*argv[: index + 1], value, *argv[index + 2 :]]
