"""Leases: which worker may run a thing now, for stages, pre-training and evaluations alike. A stage
job holds its policy's lease (``policy_lease``: one worker trains a policy at a time, its stages in
order); any other job holds its own (``job_lease``).

A lease is held until ``expires_at`` (unix seconds) unless renewed, so a dead worker's claim lapses
by itself. Taking one is one conditional UPDATE of its row (free, lapsed or already ours), which
SQLite and PostgreSQL apply atomically; the functions take the caller's session and never commit.
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import or_, select, update
from sqlalchemy.orm import Session

from service.registry.models import Lease


def policy_lease(policy_id: int) -> str:
    return f"policy:{policy_id}"


def job_lease(job_id: int) -> str:
    return f"job:{job_id}"


@dataclass(frozen=True)
class Holder:
    owner: str | None
    expires_at: float

    def live(self, now: float) -> bool:
        return self.owner is not None and self.expires_at > now


def take(session: Session, name: str, owner: str, now: float, ttl_s: float) -> bool:
    """Hold lease ``name`` until ``now + ttl_s`` if it is free, lapsed or ``owner``'s already; a lease
    taken for the first time is a new row (two first takers: the second flush is an IntegrityError)."""
    taken = session.execute(
        update(Lease)
        .where(Lease.name == name, or_(Lease.owner.is_(None), Lease.owner == owner, Lease.expires_at < now))
        .values(owner=owner, expires_at=now + ttl_s)
    ).rowcount
    if taken:
        return True
    if session.get(Lease, name) is not None:
        return False
    session.add(Lease(name=name, owner=owner, expires_at=now + ttl_s))
    session.flush()
    return True


def renew(session: Session, name: str, owner: str, now: float, ttl_s: float) -> bool:
    """Extend ``owner``'s lease; False when it is no longer theirs (it lapsed and someone took it)."""
    renewed = session.execute(
        update(Lease).where(Lease.name == name, Lease.owner == owner).values(expires_at=now + ttl_s)
    ).rowcount
    return bool(renewed)


def release(session: Session, name: str, owner: str) -> None:
    """Give ``owner``'s lease back (nothing when it is someone else's by now)."""
    session.execute(
        update(Lease).where(Lease.name == name, Lease.owner == owner).values(owner=None, expires_at=0.0)
    )


def holder(session: Session, name: str) -> Holder:
    row = session.get(Lease, name)
    return Holder(None, 0.0) if row is None else Holder(row.owner, float(row.expires_at))


def lapsed(session: Session, names: list[str], now: float) -> set[str]:
    """Of ``names``, the leases no one holds: free, lapsed, or never taken."""
    live = session.scalars(
        select(Lease.name).where(Lease.name.in_(names), Lease.owner.is_not(None), Lease.expires_at >= now)
    )
    return set(names) - set(live)


def held_by(session: Session, owner_prefix: str, now: float) -> list[str]:
    """The live leases whose owner starts with ``owner_prefix`` (one worker process's: ``host:pid:``)."""
    query = select(Lease.name).where(
        Lease.owner.startswith(owner_prefix, autoescape=True), Lease.expires_at >= now
    )
    return sorted(session.scalars(query))
