"""`clare healthcheck` on a worker of the embedded (SQLite) broker, which carries no remote-control
ping, with the solo pool `clare serve` runs it in: healthy while idle (it runs a ping task) and while
it trains (it holds the policy's lease), unhealthy for a process that consumes nothing."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from service.core.config import Settings
from tests.test_worker_flow import LONG_STAGE_STEPS, _celery_api, _training
from tests.test_worker_support import (
    start_worker,
    stop_worker,
    submit_stage,
    upload_task,
    wait_for,
    worker_env,
)

CLARE = str(Path(sys.executable).parent / "clare")


def _check(pid: int, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    command = [CLARE, "healthcheck", "--pid", str(pid), "--timeout", "5"]
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.celery
@pytest.mark.slow
def test_an_embedded_worker_is_healthy_idle_and_while_it_trains(settings: Settings, tmp_path: Path) -> None:
    settings = settings.model_copy(update={"stage_lease_s": 4.0})
    env, log = worker_env(settings), tmp_path / "worker.log"
    for api in _celery_api(settings):
        api.create_policy("arm")
        dataset = upload_task(api, "arm", "task 0", 0, tmp_path / "d0")
        worker = start_worker(env, log)  # --pool=solo: a job blocks the process, as in the embedded one
        try:

            def healthy(pid: int = worker.pid) -> subprocess.CompletedProcess[str] | None:
                done = _check(pid, env)
                return done if done.returncode == 0 else None

            idle = wait_for(healthy, 90, "the idle worker to be healthy", log)
            assert "answers" in idle.stdout
            submit_stage(api, "arm", dataset, adapter_steps=LONG_STAGE_STEPS * 4)
            _training(api, 1, log)
            busy = _check(worker.pid, env)
            assert busy.returncode == 0, busy.stderr
            assert "busy: holds" in busy.stdout and "policy" in busy.stdout

            sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)", "worker"])
            try:
                stranger = _check(sleeper.pid, env)  # a 'worker' that holds nothing and answers nothing
            finally:
                sleeper.kill()
                sleeper.wait()
            assert stranger.returncode == 1 and "holds no lease" in stranger.stderr
        finally:
            stop_worker(worker, signal.SIGKILL)
