"""The Celery application, configured from CLARE_* settings for either transport.

Embedded default: kombu's SQLite-backed transport and a database result backend, so one machine
with no servers runs everything. Production: Redis, any number of workers. Jobs travel on one queue
per kind (``service.jobs.queue.TASK_QUEUES``); a worker started without ``-Q`` consumes all of
them, and Celery's default queue, so the embedded worker and a plain ``clare worker`` run every job.
"""

from __future__ import annotations

from celery import Celery
from kombu import Queue

from service.core.config import Settings, get_settings
from service.jobs.queue import JOB_QUEUES, TASK_QUEUES

# Where untyped tasks (clare.ping) go; a worker without -Q consumes it beside JOB_QUEUES.
DEFAULT_QUEUE = "celery"
# Longer than any stage is allowed to train, so Redis never redelivers a stage that is still running.
VISIBILITY_TIMEOUT_S = 12 * 3600


def make_celery(settings: Settings) -> Celery:
    """The worker's Celery app on the settings' broker: late acknowledgement, one message at a time,
    a queue per kind of job."""
    settings.ensure_dirs()
    app = Celery(
        "clare", broker=settings.broker_url, backend=settings.result_backend, include=["worker.tasks"]
    )
    app.conf.update(
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        # A stage is acknowledged only once it has finished; a worker that dies mid-stage gives it back.
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_track_started=True,
        broker_connection_retry_on_startup=True,
        result_extended=True,
        worker_hijack_root_logger=False,
        task_default_queue=DEFAULT_QUEUE,
        task_queues=[Queue(name) for name in (DEFAULT_QUEUE, *JOB_QUEUES)],
        # The worker's own sends (the start-up and periodic sweeps) take the queues the API's do.
        task_routes={task: {"queue": queue} for task, queue in TASK_QUEUES.items()},
    )
    if settings.broker_url.startswith(("redis://", "rediss://")):
        # The SQLite transport hands its options to create_engine, so this is for Redis only.
        app.conf.broker_transport_options = {"visibility_timeout": VISIBILITY_TIMEOUT_S}
    return app


app = make_celery(get_settings())
