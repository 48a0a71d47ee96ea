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
from tests.test_service_support import STATE_SCHEMA, Api
from tests.test_serving_refresh import warmed
from tests.test_worker_serve import _free_port
from tests.test_worker_support import wait_for, worker_env

ROOT = Path(__file__).resolve().parents[1]

# One API process's share of the traffic, then (for the scraper) the exposition of all of them.
PROCESS = textwrap.dedent(
    """
    import os, sys
    from service.core.metrics import Metrics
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
    from service.core.metrics import Metrics

    monkeypatch.delenv("PROMETHEUS_MULTIPROC_DIR", raising=False)
    metrics = Metrics(queue_depth=lambda: 0)
    metrics.observe_served("arm", 3)
    assert 'clare_model_version_served{policy="arm"} 3.0' in metrics.render().decode()


def _act_on_a_new_connection(base: str, key: str) -> dict:
    """One act on a connection of its own, so the kernel may hand it to either process."""
    observation = {"observation": {"observation.state": [0.1, -0.2, 0.3, 0.0]}, "task": "push", "seed": 1}
    with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=120) as client:
        response = client.post("/v1/policies/arm/act", json=observation)
    assert response.status_code == 200, response.text
    return response.json()


def _served(base: str, key: str) -> tuple[str, list[tuple[str, str]]]:
    with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=60) as client:
        text = client.get("/metrics").text
    return text, re.findall(r'clare_model_version_served\{pid="(\d+)",policy="arm"\} (\S+)', text)


@pytest.mark.slow
def test_serve_with_two_api_processes_that_swap_versions_on_their_own(
    settings: Settings, tmp_path: Path
) -> None:
    from tests.test_service_support import make_api

    for api in make_api(settings):  # the registry and store the processes share, set up in-process
        _two_api_processes(api, settings, tmp_path)


def _two_api_processes(api: Api, settings: Settings, tmp_path: Path) -> None:
    from clare.continual import ClareConfig, load_version, run_stage, save_stage
    from service.store import materialize, put_directory
    from tests.test_service_act import _publish_stage
    from tests.test_service_support import episodes, hdf5_file

    policy = api.create_policy("arm", STATE_SCHEMA, clare_overrides={"adapter_width": 8})
    demos = episodes(STATE_SCHEMA, count=2, length=20, task="push")
    assert api.upload("arm", hdf5_file(demos, tmp_path)).status_code == 201
    robot, viewer = api.keys["robot"], api.keys["viewer"]
    port, log = _free_port(), tmp_path / "serve.log"
    command = [sys.executable, "-c", "from clare_cli import app; app()", "serve", "--port", str(port)]
    command += ["--workers", "2", "--no-worker"]
    env = worker_env(
        settings, PROMETHEUS_MULTIPROC_DIR=str(tmp_path / "metrics"), CLARE_SERVING_REFRESH_S="0"
    )
    serve = subprocess.Popen(
        command, env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT, start_new_session=True
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_for(lambda: warmed(base, viewer, 2), 120, "both API processes to warm", log)
        first = [_act_on_a_new_connection(base, robot) for _ in range(12)]
        assert {a["model_version"] for a in first} == {0}
        assert all(a["actions"] == first[0]["actions"] for a in first)  # every process answers alike
        for _ in range(4):  # whichever process is scraped reports all twelve
            text, served = _served(base, viewer)
            assert 'clare_act_duration_seconds_count{encoding="json",policy="arm"} 12.0' in text, text
        assert 1 <= len(served) <= 2 and {version for _, version in served} == {"0.0"}
        assert serve.pid not in [int(pid) for pid, _ in served]

        model = load_version(materialize(api.store, policy["base_artifact"], tmp_path / "cache"), [])
        config = ClareConfig.from_dict(
            {**policy["policy_config"]["clare"], "adapter_steps": 2, "discriminator_steps": 2}
        )
        run_stage(model, demos, config)
        key = put_directory(api.store, save_stage(model, 1, tmp_path / "stage1"))
        _publish_stage(api, policy, tmp_path, 1, key)

        # each process notices version 1 itself and swaps it in once loaded, answering with version 0
        # until then, never with an error
        def swapped() -> bool:
            answers = [_act_on_a_new_connection(base, robot)["model_version"] for _ in range(12)]
            return answers == [1] * 12 and {v for _, v in _served(base, viewer)[1]} == {"1.0"}

        wait_for(swapped, 120, "both processes to serve version 1", log)
    finally:
        os.killpg(serve.pid, signal.SIGTERM)
        try:
            serve.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(serve.pid, signal.SIGKILL)
            serve.wait()


def test_serve_workers_migrates_once_and_hands_uvicorn_the_factory(
    settings: Settings, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import uvicorn

    from clare_cli import serve as serve_module
    from service.core.config import get_settings

    metrics = tmp_path / "metrics"
    metrics.mkdir()
    (metrics / "counter_123.db").write_bytes(b"an earlier run's samples")
    monkeypatch.setenv("PROMETHEUS_MULTIPROC_DIR", str(metrics))
    monkeypatch.setenv("CLARE_DEV_NO_AUTH", "false")
    from service.registry import migrate

    calls: list[tuple[object, dict]] = []
    monkeypatch.setattr(uvicorn, "run", lambda target, **options: calls.append((target, options)))
    migrated: list[str] = []
    upgrade = migrate.upgrade
    monkeypatch.setattr(migrate, "upgrade", lambda url: (migrated.append(url), upgrade(url)))
    serve_module.serve(host="127.0.0.1", port=0, dev_no_auth=True, worker=False, workers=3)
    [(target, options)] = calls
    assert target == "clare_cli.serve:api_process"
    assert options["workers"] == 3 and options["factory"] is True
    assert options["ws_max_size"] == settings.max_request_bytes
    assert list(metrics.iterdir()) == []  # samples of an earlier run would be added to this one's
    get_settings.cache_clear()  # what a fresh API process reads from the environment left for it
    app = serve_module.api_process().build()  # what the process serves once it has built it
    assert app.state.services.auth_enabled is False  # --dev-no-auth reached the processes
    assert migrated == [settings.database_url]  # by clare serve, once; not by each API process


def test_serve_threads_sets_the_torch_threads_of_every_api_process(
    settings: Settings, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch
    import uvicorn
    from typer.testing import CliRunner

    from clare_cli import app as cli
    from clare_cli import serve as serve_module
    from service.core.config import get_settings

    shown = CliRunner().invoke(cli, ["serve", "--help"], terminal_width=200)
    assert shown.exit_code == 0 and "--threads" in shown.output and "torch CPU threads" in shown.output
    assert CliRunner().invoke(cli, ["serve", "--threads", "0"]).exit_code == 2  # refused, not served

    monkeypatch.setenv("CLARE_SERVING_THREADS", "0")  # restored after the test, as serve changes it
    monkeypatch.setenv("PROMETHEUS_MULTIPROC_DIR", str(tmp_path / "metrics"))
    targets: list[object] = []
    monkeypatch.setattr(uvicorn, "run", lambda target, **options: targets.append(target))
    before = torch.get_num_threads()
    try:
        serve_module.serve(host="127.0.0.1", port=0, dev_no_auth=False, worker=False, workers=1, threads=2)
        targets[-1].build()  # type: ignore[attr-defined]  (what the one API process builds)
        assert torch.get_num_threads() == 2
        serve_module.serve(host="127.0.0.1", port=0, dev_no_auth=False, worker=False, workers=2, threads=3)
        get_settings.cache_clear()  # each process of --workers reads the environment serve left
        serve_module.api_process().build()
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)
        get_settings.cache_clear()
