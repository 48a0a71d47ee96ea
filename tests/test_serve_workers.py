"""Several API processes: metrics are summed over them whichever process is scraped, the served
version is reported per live process, and ``clare serve --workers 2`` answers act with counts that
add up across its processes."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import httpx
import pytest

from service.core.config import Settings
from service.core.security import Role, create_api_key
from service.registry import migrate
from service.registry.session import session_scope
from tests.test_service_support import STATE_SCHEMA, TINY
from tests.test_worker_serve import _free_port, _healthy
from tests.test_worker_support import wait_for, worker_env

ROOT = Path(__file__).resolve().parents[1]

# One API process's share of the traffic, then (for the scraper) the exposition of all of them.
PROCESS = textwrap.dedent(
    """
    import os, sys
    from service.metrics import Metrics
    metrics = Metrics(queue_depth=lambda: 7)
    acts, version = int(sys.argv[1]), int(sys.argv[2])
    for _ in range(acts):
        metrics.act_latency.labels("arm", "msgpack").observe(0.01)
    metrics.observe_batch("arm", acts)
    metrics.observe_queue("arm", acts)
    metrics.observe_served("arm", version)
    if sys.argv[3] == "scrape":
        sys.stdout.write(f"pid={os.getpid()}\\n" + metrics.render().decode())
    """
)


def _process(directory: Path, acts: int, version: int, scrape: bool) -> str:
    env = {**os.environ, "PROMETHEUS_MULTIPROC_DIR": str(directory), "PYTHONPATH": str(ROOT)}
    command = [sys.executable, "-c", PROCESS, str(acts), str(version), "scrape" if scrape else "-"]
    return subprocess.run(command, env=env, check=True, capture_output=True, text=True).stdout


def test_multiprocess_metrics_add_up_over_processes(tmp_path: Path) -> None:
    _process(tmp_path, acts=3, version=1, scrape=False)  # a process that served and has exited
    text = _process(tmp_path, acts=2, version=2, scrape=True)
    pid = text.splitlines()[0].removeprefix("pid=")
    assert 'clare_act_duration_seconds_count{encoding="msgpack",policy="arm"} 5.0' in text
    assert 'clare_act_batch_size_count{policy="arm"} 2.0' in text
    assert 'clare_act_batch_size_sum{policy="arm"} 5.0' in text
    # the queue depth is summed over live processes only; the version is per live process
    assert 'clare_act_queue_depth{policy="arm"} 2.0' in text
    served = re.findall(r"clare_model_version_served\{(.*)\} (\S+)", text)
    assert served == [(f'pid="{pid}",policy="arm"', "2.0")], served
    assert "clare_stage_queue_depth 7.0" in text  # read from the registry once, by the scraped process


def test_metrics_of_a_single_process_have_no_pid(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from service.metrics import Metrics

    monkeypatch.delenv("PROMETHEUS_MULTIPROC_DIR", raising=False)
    metrics = Metrics(queue_depth=lambda: 0)
    metrics.observe_served("arm", 3)
    assert 'clare_model_version_served{policy="arm"} 3.0' in metrics.render().decode()


@pytest.mark.slow
def test_serve_with_two_api_processes(settings: Settings, tmp_path: Path) -> None:
    migrate.upgrade(settings.database_url)
    with session_scope(settings.database_url) as session:
        admin = create_api_key(session, Role.admin, "admin")[1]
    port, log = _free_port(), tmp_path / "serve.log"
    command = [sys.executable, "-c", "from clare_cli import app; app()", "serve", "--port", str(port)]
    command += ["--workers", "2", "--no-worker"]
    serve = subprocess.Popen(
        command,
        env=worker_env(settings, PROMETHEUS_MULTIPROC_DIR=str(tmp_path / "metrics")),
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    base = f"http://127.0.0.1:{port}"
    auth = {"Authorization": f"Bearer {admin}"}
    try:
        wait_for(lambda: _healthy(port), 120, "the API processes to answer", log)
        body = {"name": "arm", "feature_schema": STATE_SCHEMA.to_dict(), "preset": "tiny", "overrides": TINY}
        assert httpx.post(f"{base}/v1/policies", json=body, headers=auth, timeout=120).status_code == 201
        observation = {"observation": {"observation.state": [0.1, -0.2, 0.3, 0.0]}, "task": "t", "seed": 1}
        chunks = []
        for _ in range(12):  # a new connection each time, so the kernel spreads them over the processes
            with httpx.Client(base_url=base, headers=auth, timeout=120) as client:
                response = client.post("/v1/policies/arm/act", json=observation)
                assert response.status_code == 200, response.text
                chunks.append(response.json()["actions"])
        assert all(chunk == chunks[0] for chunk in chunks)  # every process answers alike
        for _ in range(4):  # whichever process is scraped reports all twelve
            with httpx.Client(base_url=base, headers=auth, timeout=60) as client:
                text = client.get("/metrics").text
            assert 'clare_act_duration_seconds_count{encoding="json",policy="arm"} 12.0' in text, text
        served = re.findall(r'clare_model_version_served\{pid="(\d+)",policy="arm"\} 0.0', text)
        assert 1 <= len(served) <= 2 and serve.pid not in map(int, served)
    finally:
        os.killpg(serve.pid, signal.SIGTERM)
        try:
            serve.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(serve.pid, signal.SIGKILL)
            serve.wait()
