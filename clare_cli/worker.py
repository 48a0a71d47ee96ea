"""``clare worker``: a Celery worker process consuming the configured broker.

A worker takes the queues it is told (``--queues``; all by default), so a deployment can give stage
training and pre-training to GPU machines and evaluations to CPU machines, and trains on the device
it is told (``--device``, or ``CLARE_WORKER_DEVICE``; ``auto`` is the GPU where there is one).
"""

from __future__ import annotations

import os

import typer


def parse_queues(queues: str) -> list[str]:
    """The comma-separated queue names, each one a queue jobs are sent to; a typo is refused, since a
    worker on a queue nobody sends to would leave the jobs it was meant for waiting forever."""
    from service.jobs.queue import JOB_QUEUES

    names = [name.strip() for name in queues.split(",") if name.strip()]
    unknown = [name for name in names if name not in JOB_QUEUES]
    if not names or unknown:
        raise typer.BadParameter(
            f"{queues!r}: name one or more of {', '.join(JOB_QUEUES)}, separated by commas"
        )
    return names


def celery_arguments(
    concurrency: int, loglevel: str, queues: list[str] | None, hostname: str | None
) -> list[str]:
    """The ``celery worker`` command line ``clare worker`` runs: without queues, every queue."""
    arguments = ["worker", f"--concurrency={concurrency}", "--pool=prefork", f"--loglevel={loglevel}"]
    if queues:
        arguments.append(f"--queues={','.join(queues)}")
    if hostname:
        arguments.append(f"--hostname={hostname}")
    return arguments


def worker(
    concurrency: int = typer.Option(1, help="Stages trained at once by this process (each uses all cores)."),
    loglevel: str = typer.Option("INFO", help="Celery log level."),
    queues: str = typer.Option(
        "",
        help="Comma-separated queues to consume: stages, evaluations, pretraining (default: all).",
    ),
    device: str = typer.Option(
        "",
        help="Where jobs train and evaluate: auto (a GPU when there is one), cpu, cuda, cuda:N "
        "(default: CLARE_WORKER_DEVICE, else auto).",
    ),
    hostname: str = typer.Option(
        "", help="Celery node name, e.g. gpu@%h; unique per worker process on a machine."
    ),
) -> None:
    """Start a worker that runs stage, evaluation and pre-training jobs from its queues."""
    from pydantic import ValidationError

    from service.core.config import get_settings
    from worker.device import DeviceUnavailable, describe, resolve_device

    chosen = parse_queues(queues) if queues else None
    if device:
        # The job processes Celery forks read their settings from the environment.
        os.environ["CLARE_WORKER_DEVICE"] = device
        get_settings.cache_clear()
    try:
        resolved = resolve_device(get_settings().worker_device)
    except (ValidationError, DeviceUnavailable) as error:
        raise typer.BadParameter(str(error), param_hint="--device / CLARE_WORKER_DEVICE") from error
    typer.echo(
        f"clare worker: device {describe(resolved)}, queues {', '.join(chosen) if chosen else 'all'}",
        err=True,
    )
    from worker.app import app

    app.worker_main(celery_arguments(concurrency, loglevel, chosen, hostname or None))
