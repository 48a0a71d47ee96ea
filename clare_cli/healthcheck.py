"""``clare healthcheck``: the container health check of the one image, whatever role it runs.

The image runs ``clare serve`` or ``clare worker`` as its main process; the check reads that
process's command line (``/proc/PID/cmdline``, PID 1 in a container) and probes what it started: an
API answers ``/readyz`` on its ``--port``, a worker answers a Celery ping addressed to its node name.
Any other command (the one-shot ``clare db upgrade``) has nothing to probe and counts as healthy.
"""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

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


def check_worker(arguments: list[str], timeout_s: float, pid: int) -> str:
    """A remote-control ping to this worker's node: it answers while it consumes the broker. A worker
    that cannot answer is healthy while it holds a live lease (a solo-pool worker, the embedded one,
    is busy training, and renews its lease while it does); on the embedded SQLite broker, which
    carries no remote control, an idle worker proves itself by running the ``clare.ping`` task."""
    from worker.app import app

    name = node_name(arguments)
    embedded = app.conf.broker_url.startswith("sqla+")
    if not embedded:
        replies = app.control.ping(destination=[name], timeout=timeout_s)
        if any(name in reply for reply in replies):
            return f"worker {name} answers"
    held = _leases_of(pid)
    if held:
        return f"worker {name} busy: holds {', '.join(held)}"
    if embedded and _runs_ping(app, pid, timeout_s):
        return f"worker {name} answers"
    raise RuntimeError(f"worker {name} did not answer a ping within {timeout_s:.0f} s and holds no lease")


def _leases_of(pid: int) -> list[str]:
    """The live leases (a policy's training, a job) held by process ``pid`` of this host."""
    import time

    from service.core.config import get_settings
    from service.registry import leases
    from service.registry.session import session_scope
    from worker.lease import process_prefix

    with session_scope(get_settings().database_url) as session:
        return leases.held_by(session, process_prefix(pid), time.time())


def _runs_ping(app: Any, pid: int, timeout_s: float) -> bool:
    """True when process ``pid`` took and answered a ``clare.ping`` task within ``timeout_s``."""
    from celery.exceptions import TimeoutError as CeleryTimeout

    result = app.send_task("clare.ping")
    try:
        answer = result.get(timeout=timeout_s)
    except CeleryTimeout:
        result.revoke()
        return False
    answered = answer.get("pid") if isinstance(answer, dict) else None
    return isinstance(answered, int) and pid in (answered, _parent(answered))


def _parent(pid: int) -> int | None:
    """The parent of process ``pid`` (a prefork worker's jobs run in its children), None if gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[1])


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
            message = check_worker(arguments, timeout, pid)
        else:
            message = f"nothing to probe in {' '.join(arguments)!r}"
    except Exception as error:  # noqa: BLE001 - any failure is "unhealthy", with its reason
        typer.echo(f"unhealthy: {type(error).__name__}: {error}", err=True)
        raise typer.Exit(1) from error
    typer.echo(message)
