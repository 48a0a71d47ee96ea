"""``clare serve``: the HTTP API under uvicorn and, on the embedded default, a worker process beside it."""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import subprocess
import sys

import typer

from service.core.config import Settings, get_settings

log = logging.getLogger("clare.service.serve")

WORKER_STOP_S = 30.0
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child, before exec: on Linux, get SIGTERM when the API process dies, even by SIGKILL."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def start_embedded_worker(settings: Settings) -> subprocess.Popen[bytes]:
    """A Celery worker on the SQLite broker, in its own process group so it can be stopped as one."""
    command = [sys.executable, "-m", "celery", "-A", "worker.app", "worker", "--pool=solo"]
    command += [f"--loglevel={settings.log_level}", "--hostname=embedded@%h"]
    return subprocess.Popen(command, start_new_session=True, preexec_fn=_die_with_parent)


def _exit_cleanly(signum: int, _frame: object) -> None:
    """uvicorn re-raises the SIGTERM it shut down on; turn it into an exit that runs ``finally``."""
    raise SystemExit(0)


def stop_embedded_worker(process: subprocess.Popen[bytes], timeout_s: float = WORKER_STOP_S) -> None:
    """Warm shutdown (the running stage finishes or, past the timeout, is resumed by the next worker)."""
    if process.poll() is not None:
        return
    os.killpg(process.pid, signal.SIGTERM)
    try:
        process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        log.warning("the embedded worker did not stop within %.0f s; killing it", timeout_s)
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()


def serve(
    host: str = typer.Option("127.0.0.1", help="Interface to listen on."),
    port: int = typer.Option(8000, help="TCP port."),
    dev_no_auth: bool = typer.Option(
        False, "--dev-no-auth", help="Development only: accept every request as admin, without keys."
    ),
    worker: bool = typer.Option(
        True, help="On the embedded (SQLite) broker, run a worker process beside the API."
    ),
) -> None:
    """Run the API; with the embedded defaults also the worker that trains stages and runs evaluations."""
    import uvicorn

    from service.app import create_app
    from service.celery_queue import CeleryStageQueue

    settings = get_settings()
    if dev_no_auth:
        settings = settings.model_copy(update={"dev_no_auth": True})
    app = create_app(settings, queue=CeleryStageQueue(settings))
    process = start_embedded_worker(settings) if worker and settings.is_embedded else None
    if process is not None:
        signal.signal(signal.SIGTERM, _exit_cleanly)
    try:
        uvicorn.run(app, host=host, port=port, log_level=settings.log_level.lower())
    finally:
        if process is not None:
            stop_embedded_worker(process)
