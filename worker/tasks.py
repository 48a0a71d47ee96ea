"""Celery tasks. Each task body is a thin shell over a function that can be called without Celery."""

from __future__ import annotations

import os
import socket

from worker.app import app


@app.task(name="clare.ping")
def ping() -> dict[str, str | int]:
    """Liveness probe: proves a worker is consuming this broker, and which one."""
    return {"host": socket.gethostname(), "pid": os.getpid()}
