"""Reading docker/compose.yaml and docker/.env.example as Docker Compose does, and turning a clare
service of the file into the process the production-topology test starts.

Holds helpers only; tests/test_deploy_files.py checks the files, tests/test_deploy_topology.py runs
the layout."""

from __future__ import annotations

import os
import re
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
HOST_ENVIRONMENT = ("PATH", "HOME", "LANG", "LC_ALL", "TMPDIR", "MUJOCO_GL", "PYOPENGL_PLATFORM")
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
    return {name: service for name, service in compose["services"].items() if "build" in service}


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
