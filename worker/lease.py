"""The per-policy training lease: at most one worker trains a policy at a time, on SQLite and PostgreSQL.

The claim is one conditional UPDATE on the policy's lease row (free, expired or already ours), which
both databases apply atomically. A holder renews it while it works; a holder that dies simply stops
renewing, and the lease lapses ``ttl_s`` seconds later.
"""

from __future__ import annotations

import os
import socket
import time
import uuid
from dataclasses import dataclass

from sqlalchemy import or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from service.registry.models import PolicyLease


def worker_identity() -> str:
    """Unique per job run, readable in the registry: host, process and a random suffix."""
    return f"{socket.gethostname()[:64]}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


@dataclass(frozen=True)
class LeaseState:
    owner: str | None
    stage_id: int | None
    expires_at: float

    def live(self, now: float | None = None) -> bool:
        return self.owner is not None and self.expires_at > (time.time() if now is None else now)


class PolicyLeases:
    """Claim, renew and release the lease of one policy for one owner."""

    def __init__(self, sessions: sessionmaker[Session], policy_id: int, owner: str, ttl_s: float) -> None:
        if ttl_s <= 0:
            raise ValueError(f"lease ttl must be positive, got {ttl_s}")
        self.sessions = sessions
        self.policy_id = policy_id
        self.owner = owner
        self.ttl_s = ttl_s

    def _ensure_row(self) -> None:
        with self.sessions() as session:
            if session.get(PolicyLease, self.policy_id) is not None:
                return
            session.add(PolicyLease(policy_id=self.policy_id, owner=None, expires_at=0.0))
            try:
                session.commit()
            except IntegrityError:  # another worker created it first
                session.rollback()

    def acquire(self, stage_id: int | None = None) -> bool:
        """Take the lease if it is free, expired or ours; True when this owner now holds it."""
        self._ensure_row()
        now = time.time()
        with self.sessions() as session:
            taken = session.execute(
                update(PolicyLease)
                .where(
                    PolicyLease.policy_id == self.policy_id,
                    or_(
                        PolicyLease.owner.is_(None),
                        PolicyLease.owner == self.owner,
                        PolicyLease.expires_at < now,
                    ),
                )
                .values(owner=self.owner, stage_id=stage_id, expires_at=now + self.ttl_s)
            ).rowcount
            session.commit()
        return taken == 1

    def renew(self, stage_id: int | None = None) -> bool:
        """Extend our lease; False when it is no longer ours (it lapsed and someone else took it)."""
        with self.sessions() as session:
            values: dict[str, object] = {"expires_at": time.time() + self.ttl_s}
            if stage_id is not None:
                values["stage_id"] = stage_id
            renewed = session.execute(
                update(PolicyLease)
                .where(PolicyLease.policy_id == self.policy_id, PolicyLease.owner == self.owner)
                .values(**values)
            ).rowcount
            session.commit()
        return renewed == 1

    def holds(self, session: Session) -> bool:
        """Inside a caller's transaction: is the lease still ours and unexpired?"""
        state = self.state(session)
        return state.owner == self.owner and state.live()

    def state(self, session: Session | None = None) -> LeaseState:
        if session is None:
            with self.sessions() as own:
                return self.state(own)
        row = session.execute(
            select(PolicyLease.owner, PolicyLease.stage_id, PolicyLease.expires_at).where(
                PolicyLease.policy_id == self.policy_id
            )
        ).first()
        return LeaseState(None, None, 0.0) if row is None else LeaseState(row[0], row[1], float(row[2]))

    def release(self) -> None:
        with self.sessions() as session:
            session.execute(
                update(PolicyLease)
                .where(PolicyLease.policy_id == self.policy_id, PolicyLease.owner == self.owner)
                .values(owner=None, stage_id=None, expires_at=0.0)
            )
            session.commit()
