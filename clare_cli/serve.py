"""``clare serve``: the HTTP API under uvicorn and, on the embedded default, a worker process beside it.

With ``--workers N`` uvicorn runs N API processes on one port. They share nothing but the registry and
the artifact store: each loads and hot-swaps its own models, batches its own act requests, and writes
its metrics to prometheus_client's multiprocess directory, so a scrape of any of them reports all.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from service.core.config import Settings, get_settings
from service.starting import StartingApp

if TYPE_CHECKING:
    from fastapi import FastAPI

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


def multiprocess_metrics_dir(settings: Settings) -> Path:
    """prometheus_client's multiprocess directory for this run, emptied of an earlier run's files and
    exported as ``PROMETHEUS_MULTIPROC_DIR`` before any API process starts (as the library requires)."""
    from service.core.metrics import MULTIPROCESS_ENV

    directory = Path(os.environ.get(MULTIPROCESS_ENV) or settings.data_dir.expanduser() / "prometheus")
    directory.mkdir(parents=True, exist_ok=True)
    for stale in directory.glob("*.db"):
        stale.unlink()
    os.environ[MULTIPROCESS_ENV] = str(directory)
    return directory


def _build(settings: Settings, migrate_db: bool) -> FastAPI:
    from service.app import create_app
    from service.jobs.queue import CeleryQueue

    if settings.serving_threads:
        import torch

        torch.set_num_threads(settings.serving_threads)
    return create_app(settings, queue=CeleryQueue(settings), migrate_db=migrate_db)


def api_process() -> StartingApp:
    """The app of one of several API processes (uvicorn's factory): settings from the environment
    ``clare serve`` left, the registry migrated by ``clare serve`` already. It listens at once and
    builds the API behind /healthz (service.starting)."""
    settings = get_settings()
    return StartingApp(lambda: _build(settings, migrate_db=False))


def server_limits(settings: Settings) -> dict[str, object]:
    """uvicorn's options for the HTTP limits: h11 with its header-size cap and the keep-alive
    timeout, and the protocol that adds header and body deadlines and the connection bound."""
    from service.core.http_protocol import connection_bound

    return {
        "http": "service.core.http_protocol:LimitedH11Protocol",
        "h11_max_incomplete_event_size": settings.http_max_header_bytes,
        "timeout_keep_alive": settings.http_keep_alive_s,
        "backlog": min(2048, connection_bound(settings.http_max_connections)),
    }


def serve(
    host: str = typer.Option("127.0.0.1", help="Interface to listen on."),
    port: int = typer.Option(8000, help="TCP port."),
    dev_no_auth: bool = typer.Option(
        False, "--dev-no-auth", help="Development only: accept every request as admin, without keys."
    ),
    worker: bool = typer.Option(
        True, help="On the embedded (SQLite) broker, run a worker process beside the API."
    ),
    workers: Annotated[
        int,
        typer.Option(
            min=1,
            help="API processes on this port, sharing only the registry and the artifact store "
            "(metrics in prometheus_client's multiprocess mode).",
        ),
    ] = 1,
    threads: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="torch CPU threads of each API process for its model calls (default: "
            "CLARE_SERVING_THREADS, else torch's own choice, OMP_NUM_THREADS or every core). With "
            "--workers N, N x threads should not exceed the cores.",
        ),
    ] = None,
    max_connections: Annotated[
        int | None,
        typer.Option(min=1, help="Most open connections per API process [CLARE_HTTP_MAX_CONNECTIONS]."),
    ] = None,
    header_timeout: Annotated[
        float | None,
        typer.Option(help="Seconds to send complete request headers [CLARE_HTTP_HEADER_TIMEOUT_S]."),
    ] = None,
    body_timeout: Annotated[
        float | None,
        typer.Option(
            help="Seconds a request body may take beyond its minimum rate [CLARE_HTTP_BODY_TIMEOUT_S]."
        ),
    ] = None,
    keep_alive: Annotated[
        float | None,
        typer.Option(help="Seconds an idle keep-alive connection stays open [CLARE_HTTP_KEEP_ALIVE_S]."),
    ] = None,
) -> None:
    """Run the API; with the embedded defaults also the worker that trains stages and runs evaluations."""
    import uvicorn

    overrides = {
        "CLARE_HTTP_MAX_CONNECTIONS": max_connections,
        "CLARE_HTTP_HEADER_TIMEOUT_S": header_timeout,
        "CLARE_HTTP_BODY_TIMEOUT_S": body_timeout,
        "CLARE_HTTP_KEEP_ALIVE_S": keep_alive,
    }
    given = {name: str(value) for name, value in overrides.items() if value is not None}
    if given:
        os.environ.update(given)  # read by every API process, as its settings
        get_settings.cache_clear()
    settings = get_settings()
    if dev_no_auth:
        settings = settings.model_copy(update={"dev_no_auth": True})
        os.environ["CLARE_DEV_NO_AUTH"] = "true"  # for the API processes of --workers
    if threads is not None:
        settings = settings.model_copy(update={"serving_threads": threads})
        os.environ["CLARE_SERVING_THREADS"] = str(threads)  # for the API processes of --workers
    options = {
        "host": host,
        "port": port,
        "log_level": settings.log_level.lower(),
        "ws_max_size": settings.max_request_bytes,
        **server_limits(settings),
    }
    if workers > 1:
        from service.registry import migrate

        migrate.upgrade(settings.database_url)  # once, not by N processes at the same time
        multiprocess_metrics_dir(settings)
        target: object = "clare_cli.serve:api_process"
        options.update(factory=True, workers=workers)
    else:
        target = StartingApp(lambda: _build(settings, migrate_db=True))
    process = start_embedded_worker(settings) if worker and settings.is_embedded else None
    if process is not None:
        signal.signal(signal.SIGTERM, _exit_cleanly)
    try:
        uvicorn.run(target, **options)  # type: ignore[arg-type]
    finally:
        if process is not None:
            stop_embedded_worker(process)
