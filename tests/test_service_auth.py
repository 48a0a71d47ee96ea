"""Every route checks its role; keys come from the CLI or the API; development mode is explicit and loud."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from clare_cli import app as cli
from clare_client.protocol import Role
from service.app import create_app
from service.core.config import Settings
from service.core.security import GRANTS
from tests.test_service_support import (
    STATE_SCHEMA,
    Api,
    api_fixture,  # noqa: F401  (fixture)
)

# (method, route template, concrete path, role needed)
ROUTES = [
    ("POST", "/v1/policies", "/v1/policies", Role.admin),
    ("POST", "/v1/policies/import", "/v1/policies/import", Role.admin),
    ("GET", "/v1/policies", "/v1/policies", Role.viewer),
    ("GET", "/v1/policies/{policy}", "/v1/policies/arm", Role.viewer),
    ("POST", "/v1/policies/{policy}/datasets", "/v1/policies/arm/datasets", Role.operator),
    ("GET", "/v1/policies/{policy}/datasets", "/v1/policies/arm/datasets", Role.viewer),
    ("GET", "/v1/policies/{policy}/datasets/{dataset_id}", "/v1/policies/arm/datasets/1", Role.viewer),
    ("POST", "/v1/policies/{policy}/stages", "/v1/policies/arm/stages", Role.operator),
    ("GET", "/v1/policies/{policy}/stages", "/v1/policies/arm/stages", Role.viewer),
    ("GET", "/v1/policies/{policy}/stages/{n}", "/v1/policies/arm/stages/1", Role.viewer),
    ("POST", "/v1/policies/{policy}/stages/{n}/cancel", "/v1/policies/arm/stages/1/cancel", Role.operator),
    ("GET", "/v1/policies/{policy}/adapters", "/v1/policies/arm/adapters", Role.viewer),
    ("GET", "/v1/policies/{policy}/discriminators", "/v1/policies/arm/discriminators", Role.viewer),
    ("GET", "/v1/policies/{policy}/evaluations", "/v1/policies/arm/evaluations", Role.viewer),
    ("POST", "/v1/policies/{policy}/evaluations", "/v1/policies/arm/evaluations", Role.operator),
    (
        "GET",
        "/v1/policies/{policy}/evaluations/jobs/{job_id}",
        "/v1/policies/arm/evaluations/jobs/1",
        Role.viewer,
    ),
    (
        "GET",
        "/v1/policies/{policy}/versions/{version}/export",
        "/v1/policies/arm/versions/0/export",
        Role.operator,
    ),
    ("GET", "/v1/policies/{policy}/act/metadata", "/v1/policies/arm/act/metadata", Role.robot),
    ("GET", "/v1/policies/{policy}/openpi/mapping", "/v1/policies/arm/openpi/mapping", Role.viewer),
    ("PUT", "/v1/policies/{policy}/openpi/mapping", "/v1/policies/arm/openpi/mapping", Role.operator),
    ("DELETE", "/v1/policies/{policy}/openpi/mapping", "/v1/policies/arm/openpi/mapping", Role.operator),
    ("POST", "/v1/pretraining", "/v1/pretraining", Role.admin),
    ("GET", "/v1/pretraining/{job_id}", "/v1/pretraining/1", Role.viewer),
    ("POST", "/v1/policies/{policy}/act", "/v1/policies/arm/act", Role.robot),
    ("POST", "/v1/keys", "/v1/keys", Role.admin),
    ("GET", "/v1/keys", "/v1/keys", Role.admin),
    ("DELETE", "/v1/keys/{key_id}", "/v1/keys/999", Role.admin),
    ("GET", "/metrics", "/metrics", Role.viewer),
]
OPEN = {("GET", "/healthz"), ("GET", "/readyz")}


def test_the_table_covers_every_route(api: Api) -> None:
    paths = api.client.get("/openapi.json").json()["paths"]
    served = {(method.upper(), path) for path, operations in paths.items() for method in operations}
    assert served == {(m, t) for m, t, _, _ in ROUTES} | OPEN


def test_roles_grant_what_the_design_says() -> None:
    assert GRANTS[Role.admin] == set(Role)
    assert GRANTS[Role.operator] == {Role.operator, Role.viewer}
    assert GRANTS[Role.viewer] == {Role.viewer}
    assert GRANTS[Role.robot] == {Role.robot}


@pytest.mark.parametrize(
    ("method", "template", "path", "needed"), ROUTES, ids=[f"{m} {t}" for m, t, _, _ in ROUTES]
)
def test_every_route_checks_its_role(api: Api, method: str, template: str, path: str, needed: Role) -> None:
    api.create_policy("arm", STATE_SCHEMA)
    missing = api.client.request(method, path)
    assert missing.status_code == 401 and missing.json()["error"]["code"] == "missing_key"
    assert missing.headers["www-authenticate"] == "Bearer"
    wrong = api.client.request(method, path, headers={"Authorization": "Bearer clare_not-a-real-key"})
    assert wrong.status_code == 401 and wrong.json()["error"]["code"] == "invalid_key"
    basic = api.client.request(method, path, headers={"Authorization": "Basic dXNlcjpwYXNz"})
    assert basic.status_code == 401
    for role in Role:
        response = api.request(method, path, role=role.value)
        if needed in GRANTS[role]:
            assert response.status_code not in (401, 403), (role, response.text)
        else:
            assert response.status_code == 403, (role, response.text)
            error = response.json()["error"]
            assert error["code"] == "forbidden" and needed.value in error["message"]


def test_health_endpoints_need_no_key(api: Api) -> None:
    assert api.client.get("/healthz").status_code == 200
    assert api.client.get("/readyz").status_code == 200


def test_development_mode_is_explicit_and_loud(settings: Settings, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="clare.service"):
        with TestClient(create_app(settings), base_url="http://localhost") as client:
            assert client.get("/v1/policies").status_code == 401
        assert "DEVELOPMENT MODE" not in caplog.text
        dev = settings.model_copy(update={"dev_no_auth": True})
        with TestClient(create_app(dev), base_url="http://localhost") as client:
            assert client.get("/v1/policies").status_code == 200
    assert "DEVELOPMENT MODE" in caplog.text and "authentication is OFF" in caplog.text


def test_cli_keys_create_prints_the_key_last_and_it_works(settings: Settings) -> None:
    runner = CliRunner()
    result = runner.invoke(cli, ["keys", "create", "--role", "viewer", "--name", "dashboard"])
    assert result.exit_code == 0, result.output
    key = result.output.strip().splitlines()[-1]
    assert key.startswith("clare_") and len(key) > 30
    with TestClient(create_app(settings), base_url="http://localhost") as client:
        headers = {"Authorization": f"Bearer {key}"}
        assert client.get("/v1/policies", headers=headers).status_code == 200
        assert client.post("/v1/keys", headers=headers, json={"role": "admin"}).status_code == 403

        listed = runner.invoke(cli, ["keys", "list"])
        assert key[:12] in listed.output and "viewer" in listed.output and key not in listed.output
        key_id = listed.output.split()[0]
        assert runner.invoke(cli, ["keys", "revoke", key_id]).exit_code == 0
        client.app.state.services.keys.clear()  # the CLI ran in another "process"
        assert client.get("/v1/policies", headers=headers).status_code == 401

    bad = runner.invoke(cli, ["keys", "create", "--role", "root"])
    assert bad.exit_code != 0 and "role must be one of" in bad.output
    assert runner.invoke(cli, ["keys", "revoke", "999"]).exit_code == 1


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.mark.slow
def test_clare_serve_runs_uvicorn_and_warns_in_dev_mode(tmp_path: Path) -> None:
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLARE_")}
    env["CLARE_DATA_DIR"] = str(tmp_path / "clare")
    process = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "from clare_cli import app; app()",
            "serve",
            "--port",
            str(port),
            "--dev-no-auth",
            "--no-worker",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                response = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1)
                break
            except httpx.TransportError:
                assert process.poll() is None, process.communicate()[0]
                assert time.monotonic() < deadline, "clare serve did not come up"
                time.sleep(0.2)
        assert response.json() == {"status": "ok"}  # alive at once; ready once the API is built
        while httpx.get(f"http://127.0.0.1:{port}/v1/policies", timeout=5).status_code == 503:  # starting
            assert process.poll() is None and time.monotonic() < deadline, "clare serve was never built"
            time.sleep(0.2)
        assert httpx.get(f"http://127.0.0.1:{port}/v1/policies", timeout=5).status_code == 200
    finally:
        process.terminate()
        output = process.communicate(timeout=20)[0]
    assert "DEVELOPMENT MODE" in output
