"""A worker's heartbeat: every ``CLARE_WORKER_HEARTBEAT_S`` seconds its row in the registry
(``service.registry.workers``) says it runs, what it consumes, and whether it reaches its broker.

It runs on a thread of the worker's main process, beside Celery's consumer, so it beats while a stage
trains. Whether the broker is reached is probed, not assumed: the consumer has a connection and a
fresh one opens now (``broker_reachable``). A worker killed stops beating (dead after three missed
beats); one stopped cleanly deletes its row (no longer expected).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any

from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from service.core.errors import registry_unreachable
from service.core.outage import broker_outage, registry_outage
from service.registry import workers

log = logging.getLogger("clare.worker.heartbeat")

PROBE_TIMEOUT_S = 3.0


def broker_reachable(consumer: Any, timeout_s: float = PROBE_TIMEOUT_S) -> bool:
    """The Celery consumer is connected and a new connection to its broker opens within ``timeout_s``."""
    if consumer.connection is None:
        broker_outage.failed("the worker heartbeat", "the consumer has no connection")
        return False
    # Redis's socket timeouts; the SQLite transport hands its options to create_engine, so none there.
    redis = str(consumer.app.conf.broker_url).startswith(("redis://", "rediss://"))
    options = {"socket_connect_timeout": timeout_s, "socket_timeout": timeout_s} if redis else {}
    try:
        with consumer.app.connection_for_write(transport_options=options) as connection:
            connection.ensure_connection(max_retries=0, timeout=timeout_s)
    except Exception as error:  # noqa: BLE001 - whatever the transport raises, it is not reached
        broker_outage.failed("the worker heartbeat", error)
        return False
    broker_outage.ok()
    return True


class Heartbeat:
    """Writes worker ``name``'s row now and every ``interval_s`` on a daemon thread until ``stop()``."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        name: str,
        queues: list[str],
        interval_s: float,
        connected: Callable[[], bool],
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.sessions = sessions
        self.name = name
        self.queues = sorted(queues)
        self.interval_s = interval_s
        self.connected = connected
        self.clock = clock
        self.started_at = clock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="clare-heartbeat", daemon=True)

    def beat(self) -> bool:
        """One heartbeat; whether the broker was reached."""
        connected = self.connected()
        with self.sessions() as session:
            workers.beat(
                session,
                self.name,
                pid=os.getpid(),
                queues=self.queues,
                connected=connected,
                started_at=self.started_at,
                now=self.clock(),
            )
            session.commit()
        registry_outage.ok()
        return connected

    def start(self) -> Heartbeat:
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop beating and delete the row: a worker stopped on purpose is not a dead one."""
        self._stop.set()
        self._thread.join(timeout=self.interval_s + PROBE_TIMEOUT_S + 5)
        try:
            with self.sessions() as session:
                workers.forget(session, self.name)
                session.commit()
        except SQLAlchemyError as error:  # it will read as dead, then be forgotten
            log.warning("%s: heartbeat row not removed (%s)", self.name, type(error).__name__)

    def _run(self) -> None:
        while True:
            try:
                self.beat()
            except SQLAlchemyError as error:
                if registry_unreachable(error):
                    registry_outage.failed("the worker heartbeat", error)
                else:
                    log.warning("%s: heartbeat not written: %s", self.name, error)
            except Exception:  # noqa: BLE001 - the heartbeat must outlive any one failure
                log.exception("%s: heartbeat failed", self.name)
            if self._stop.wait(self.interval_s):
                return
