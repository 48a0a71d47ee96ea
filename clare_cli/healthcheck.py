"""``clare healthcheck``: the container health check of the one image, whatever role it runs.

The image runs ``clare serve`` or ``clare worker`` as its main process; the check reads that
process's command line (``/proc/PID/cmdline``, PID 1 in a container) and probes what it started: an
API answers ``/readyz`` on its ``--port``, a worker answers a Celery ping addressed to its node name.
Any other command (the one-shot ``clare db upgrade``) has nothing to probe and counts as healthy.
"""

from __future__ import annotations

import socket
from pathlib import Path

import typer

DEFAULT_PORT = 8000


def command_line(pid: int) -> list[str]:
    """The arguments process ``pid`` was started with."""
    raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    return [part.decode(errors="replace") for part in raw.split(b"\0") if part]


def option(arguments: list[str], name: str) -> str | None:
    """The value of ``--name VALUE`` or ``--name=VALUE`` in ``arguments``, if given."""
    for index, argument in enumerate(arguments):
        if argument == name and index + 1 < len(arguments):
            return arguments[index + 1]
        if argument.startswith(f"{name}="):
            return argument.split("=", 1)[1]
    return None


def role_of(arguments: list[str]) -> str | None:
    """``serve`` or ``worker`` when those are the ``clare`` subcommand in ``arguments``."""
    for argument in arguments:
        if argument in ("serve", "worker"):
            return argument
    return None


def check_api(arguments: list[str], timeout_s: float) -> str:
    """The API's readiness (database, store, models, a live worker on every job queue): raises unless
    ``/readyz`` answers 200, and says whether it is ready or degraded."""
    import httpx

    port = int(option(arguments, "--port") or DEFAULT_PORT)
    response = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=timeout_s)
    if response.status_code != 200:
        raise RuntimeError(f"/readyz answered {response.status_code}: {response.text[:500]}")
    # "degraded": a worker is dead or disconnected, its queues covered by others (healthy, but said).
    return f"api on port {port} {response.json().get('status', 'ready')}"


def node_name(arguments: list[str]) -> str:
    """The worker's Celery node name as Celery expands it (``%h`` is this host's name)."""
    from celery.utils.nodenames import default_nodename, host_format

    given = option(arguments, "--hostname")
    return (
        host_format(default_nodename(given), hostname=socket.gethostname())
        if given
        else default_nodename(None)
    )


def check_worker(arguments: list[str], timeout_s: float) -> str:
    """A remote-control ping to this worker's node: it answers only while it consumes the broker."""
    from worker.app import app

    name = node_name(arguments)
    replies = app.control.ping(destination=[name], timeout=timeout_s)
    if not any(name in reply for reply in replies):
        raise RuntimeError(f"worker {name} did not answer a ping within {timeout_s:.0f} s")
    return f"worker {name} answers"


def healthcheck(
    pid: int = typer.Option(1, help="The process to check: a container's main process by default."),
    timeout: float = typer.Option(5.0, help="Seconds to wait for an answer."),
) -> None:
    """Exit 0 if the API or worker running as PID answers, 1 (with the reason) otherwise."""
    arguments = command_line(pid)
    role = role_of(arguments)
    try:
        if role == "serve":
            message = check_api(arguments, timeout)
        elif role == "worker":
            message = check_worker(arguments, timeout)
        else:
            message = f"nothing to probe in {' '.join(arguments)!r}"
    except Exception as error:  # noqa: BLE001 - any failure is "unhealthy", with its reason
        typer.echo(f"unhealthy: {type(error).__name__}: {error}", err=True)
        raise typer.Exit(1) from error
    typer.echo(message)
