"""``clare worker``: a Celery worker process consuming the configured broker."""

from __future__ import annotations

import typer


def worker(
    concurrency: int = typer.Option(1, help="Stages trained at once by this process (each uses all cores)."),
    loglevel: str = typer.Option("INFO", help="Celery log level."),
) -> None:
    """Start a worker that runs stage and evaluation jobs."""
    from worker.app import app

    app.worker_main(["worker", f"--concurrency={concurrency}", "--pool=prefork", f"--loglevel={loglevel}"])
