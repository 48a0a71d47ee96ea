"""Idempotency keys in the registry: the first answer to each creating POST sent with an
``Idempotency-Key`` (stages, evaluations, dataset uploads, imports), so a client that retries a
request whose answer it never saw gets the first answer again, and nothing is created twice.

The key is reserved (``idempotent_requests``, unique per caller, key and route) before any work
starts, in its own transaction, so of two identical requests racing only one does the work; the other
is told to retry (``StillRunning``) while it runs. The finished answer is stored in the creating
transaction; a failed request releases the key, so its retry runs again. The same key sent with a
different request is ``KeyReused``. A reservation left by a process that died is taken over after
``STALE_AFTER_S``. The API's side (the header, the answers) is ``service.api.idempotency``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.registry.models import IdempotentRequest, utcnow

PENDING = 0  # the status of a reservation whose request is still running
STALE_AFTER_S = 600.0


class KeyReused(Exception):
    """The key was first sent with a different request."""


class StillRunning(Exception):
    """A request with the key is still running."""


@dataclass(frozen=True)
class Replay:
    """The answer the first request with the key got."""

    status: int
    body: dict[str, Any]


@dataclass
class Idempotency:
    """One request's use of a key; ``replay`` is the stored answer when the request was made before."""

    session: Session
    row: IdempotentRequest | None
    replay: Replay | None = None
    _done: bool = field(default=False)

    def complete(self, status: int, body: dict[str, Any]) -> None:
        """Store the answer, in the caller's transaction (commit it with what it created)."""
        if self.row is not None:
            self.row.status = status
            self.row.body = body
            self._done = True


def _find(session: Session, owner: str, key: str, scope: str) -> IdempotentRequest | None:
    return session.scalars(
        select(IdempotentRequest).where(
            IdempotentRequest.owner == owner, IdempotentRequest.key == key, IdempotentRequest.scope == scope
        )
    ).first()


def _stale(row: IdempotentRequest) -> bool:
    created = row.created_at if row.created_at.tzinfo else row.created_at.replace(tzinfo=utcnow().tzinfo)
    return utcnow() - created > timedelta(seconds=STALE_AFTER_S)


def _reserve(session: Session, owner: str, key: str, scope: str, print_: str) -> IdempotentRequest | Replay:
    for _ in range(3):
        existing = _find(session, owner, key, scope)
        if existing is not None:
            if existing.fingerprint != print_:
                raise KeyReused(key)
            if existing.status != PENDING:
                return Replay(existing.status, existing.body)
            if not _stale(existing):
                raise StillRunning(key)
            session.delete(existing)  # its process died with it
            session.commit()
        row = IdempotentRequest(
            owner=owner, key=key, scope=scope, fingerprint=print_, status=PENDING, body={}
        )
        session.add(row)
        try:
            session.commit()
            return row
        except IntegrityError:  # an identical request reserved it a moment ago
            session.rollback()
    raise StillRunning(key)


@contextmanager
def idempotent(
    session: Session, owner: str, key: str | None, scope: str, print_: str
) -> Iterator[Idempotency]:
    """Reserve ``key`` of ``owner`` for this request (nothing to do without one). The caller returns
    ``replay`` when it is set, else does its work and calls ``complete`` before its final commit; if the
    work fails, or ends without ``complete``, the reservation is released."""
    if key is None:
        yield Idempotency(session, None)
        return
    reserved = _reserve(session, owner, key, scope, print_)
    if isinstance(reserved, Replay):
        yield Idempotency(session, None, replay=reserved)
        return
    guard = Idempotency(session, reserved)
    try:
        yield guard
    finally:
        if not guard._done or reserved.status == PENDING:
            session.rollback()
            session.execute(delete(IdempotentRequest).where(IdempotentRequest.id == reserved.id))
            session.commit()
