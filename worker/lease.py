"""A worker's hold on what it runs: a policy's stage training or a job, through one lease
(service.registry.leases), so at most one worker runs each at a time, on SQLite and PostgreSQL alike.

The holder renews it while it works (``worker.monitor`` does, on its thread); a holder that dies
simply stops renewing, and the lease lapses ``ttl_s`` seconds later for another worker to take.
"""

from __future__ import annotations

import os
import socket
import time
import uuid

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from service.registry import leases
from service.registry.leases import Holder


def process_prefix(pid: int) -> str:
    """What the identities of process ``pid`` of this host start with (``clare healthcheck`` reads it)."""
    return f"{socket.gethostname()[:64]}:{pid}:"


def worker_identity() -> str:
    """Unique per job run, readable in the registry: host, process and a random suffix."""
    return f"{process_prefix(os.getpid())}{uuid.uuid4().hex[:8]}"


class LeaseLost(Exception):
    """Another worker holds the lease now, so this one must stop without publishing anything."""


class LeaseHolder:
    """Take, renew and give back one lease (``service.registry.leases.policy_lease`` or ``job_lease``)
    for one owner; each call is its own transaction, but ``holds``, which reads the caller's."""

    def __init__(
        self, sessions: sessionmaker[Session], name: str, ttl_s: float, owner: str | None = None
    ) -> None:
        if ttl_s <= 0:
            raise ValueError(f"lease ttl must be positive, got {ttl_s}")
        self.sessions = sessions
        self.name = name
        self.ttl_s = ttl_s
        self.owner = owner or worker_identity()

    def acquire(self) -> bool:
        """Take the lease if it is free, lapsed or ours; True when this owner now holds it."""
        with self.sessions() as session:
            try:
                taken = leases.take(session, self.name, self.owner, time.time(), self.ttl_s)
                session.commit()
            except IntegrityError:  # another worker took it for the first time a moment ago
                session.rollback()
                return False
        return taken

    def renew(self) -> bool:
        """Extend our lease; False when it is no longer ours (it lapsed and someone else took it)."""
        with self.sessions() as session:
            renewed = leases.renew(session, self.name, self.owner, time.time(), self.ttl_s)
            session.commit()
        return renewed

    def holds(self, session: Session) -> bool:
        """Inside a caller's transaction: is the lease still ours and unexpired?"""
        held = leases.holder(session, self.name)
        return held.owner == self.owner and held.live(time.time())

    def state(self) -> Holder:
        with self.sessions() as session:
            return leases.holder(session, self.name)

    def release(self) -> None:
        with self.sessions() as session:
            leases.release(session, self.name, self.owner)
            session.commit()
