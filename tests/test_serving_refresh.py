"""A stage taught with no act calls while it trains is served at once: with a real worker and
`clare serve` (one API process, and two), the first unpinned act 5 s after the stage is ready answers
from the new version, which every process has loaded before that act arrives."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from service.core.config import Settings
from tests.test_service_support import make_api
from tests.test_worker_serve import _free_port
from tests.test_worker_support import (
    QUICK,
    stage_row,
    start_worker,
    stop_worker,
    upload_task,
    wait_for,
    worker_env,
)

OBSERVATION = {"observation": {"observation.state": [0.1, -0.2, 0.3, 0.0]}, "task": "task 0", "seed": 1}
AFTER_READY_S = 5.0


def warmed(base: str, key: str, processes: int) -> bool:
    """True once every API process has warmed policy 'arm' (each reports the version it serves)."""
    try:
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=10) as client:
            response = client.get("/metrics")
    except httpx.HTTPError:
        return False
    served = re.findall(r'clare_model_version_served\{(?:pid="\d+",)?policy="arm"\}', response.text)
    return response.status_code == 200 and len(served) == processes


def _act(base: str, key: str) -> int:
    """One unpinned act on a connection of its own (so either API process may take it): its version."""
    with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=60) as client:
        response = client.post("/v1/policies/arm/act", json=OBSERVATION)
    assert response.status_code == 200, response.text
    return int(response.json()["model_version"])


def _served(base: str, key: str) -> set[str]:
    """The version each live API process serves, from the metrics (no act involved)."""
    with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=60) as client:
        text = client.get("/metrics").text
    return set(re.findall(r'clare_model_version_served\{(?:pid="\d+",)?policy="arm"\} (\S+)', text))


@pytest.mark.celery
@pytest.mark.slow
@pytest.mark.parametrize("processes", [1, 2])
def test_a_stage_taught_without_traffic_is_served_5_s_after_it_is_ready(
    settings: Settings, tmp_path: Path, processes: int
) -> None:
    settings = settings.model_copy(update={"stage_lease_s": 4.0})
    for api in make_api(settings):
        api.create_policy("arm")
        dataset = upload_task(api, "arm", "task 0", 0, tmp_path / "d0")
        robot, viewer, operator = api.keys["robot"], api.keys["viewer"], api.keys["operator"]
        port, log = _free_port(), tmp_path / "serve.log"
        command = [sys.executable, "-c", "from clare_cli import app; app()", "serve", "--port", str(port)]
        command += ["--workers", str(processes), "--no-worker"]
        env = worker_env(settings)  # the default refresh interval
        if processes > 1:
            env["PROMETHEUS_MULTIPROC_DIR"] = str(tmp_path / "metrics")
        serve = subprocess.Popen(
            command, env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT, start_new_session=True
        )
        worker = start_worker(worker_env(settings), tmp_path / "worker.log")
        base = f"http://127.0.0.1:{port}"
        try:
            wait_for(lambda b=base, v=viewer: warmed(b, v, processes), 120, "the API processes to warm", log)
            assert {_act(base, robot) for _ in range(6 * processes)} == {0}
            body = {"dataset_id": dataset, "hyperparameters": QUICK}
            response = httpx.post(
                f"{base}/v1/policies/arm/stages",
                json=body,
                headers={"Authorization": f"Bearer {operator}"},
                timeout=60,
            )
            assert response.status_code == 202, response.text
            # no act while it trains; only the stage's row is read
            wait_for(lambda a=api: stage_row(a, "arm", 1)["status"] == "ready", 150, "stage 1", log)
            time.sleep(AFTER_READY_S)
            started = time.monotonic()
            assert _act(base, robot) == 1, log.read_text()[-3000:]  # the first unpinned act
            assert time.monotonic() - started < 3.0  # without waiting for a load
            # every process had loaded version 1 (the other one without an act asking for it) ...
            assert _served(base, viewer) == {"1.0"}
            # ... and answers from it
            assert [_act(base, robot) for _ in range(6 * processes)] == [1] * 6 * processes
        finally:
            stop_worker(worker)
            os.killpg(serve.pid, signal.SIGTERM)
            try:
                serve.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(serve.pid, signal.SIGKILL)
                serve.wait()


def test_an_api_process_is_ready_once_it_has_warmed_its_models(
    settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    import threading

    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.registry.versions import VersionLoader

    for api in make_api(settings):
        policy = api.create_policy("arm")
    release, loading = threading.Event(), threading.Event()
    load = VersionLoader.load

    def slow_load(self: VersionLoader, policy_id: int, version: int) -> object:
        loading.set()
        assert release.wait(30)
        return load(self, policy_id, version)

    monkeypatch.setattr(VersionLoader, "load", slow_load)
    app = create_app(settings, migrate_db=False)  # a fresh API process over the same registry
    with TestClient(app, base_url="http://localhost") as client:
        assert loading.wait(30)  # warming started once the app started, with no act
        assert client.get("/healthz").status_code == 200  # alive at once ...
        response = client.get("/readyz")  # ... but not ready while the models load
        assert response.status_code == 503, response.text
        message = response.json()["error"]["message"]
        assert "warming" in message and "'arm'" not in message  # policy names are for readers' keys
        release.set()
        wait_for(lambda: client.get("/readyz").status_code == 200, 30, "the API to be ready")
        holder = app.state.services.pool.holder(policy["id"])
        assert holder.current is not None and holder.current.version == 0  # loaded before any act


@pytest.mark.parametrize("preload", [0, 1])
def test_policies_beyond_the_preload_bound_load_on_their_first_act(settings: Settings, preload: int) -> None:
    for api in make_api(settings.model_copy(update={"serving_refresh_s": 0.0, "serving_preload": preload})):
        first, second = api.create_policy("arm"), api.create_policy("leg")
        pool = api.app.state.services.pool
        if preload:
            wait_for(lambda p=pool, i=first["id"]: p.holder(i).current is not None, 30, "arm to be preloaded")
        time.sleep(0.5)  # several refresher passes
        loaded = {pid for pid, holder in pool._holders.items() if holder.current is not None}
        assert loaded == ({first["id"]} if preload else set())  # by id, up to the bound
        body = {"observation": {"observation.state": [0.1, -0.2, 0.3, 0.0]}, "task": "t", "seed": 1}
        assert api.request("POST", "/v1/policies/leg/act", role="robot", json=body).status_code == 200
        assert pool.holder(second["id"]).current is not None  # held from now on, so kept current
        assert second["id"] in {pid for pid, _, _ in pool.published()}
