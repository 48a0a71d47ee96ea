"""``Idempotency-Key`` on the POSTs that create something (stages, evaluations, dataset uploads,
imports): a client that retries a request whose answer it never saw gets the first answer again,
and nothing is created twice.

The key is reserved in the registry (``idempotent_requests``, unique per caller, key and route)
before any work starts, in its own transaction, so of two identical requests racing only one does the
work; the other is told to retry (409 ``idempotency_in_progress``) while it runs. The finished answer
is stored in the creating transaction; a failed request releases the key, so its retry runs again. The
same key sent with a different request is a 422 ``idempotency_key_reused``. A reservation left by a
process that died is taken over after ``STALE_AFTER_S``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Annotated, Any

from fastapi import Header
from fastapi.responses import JSONResponse
from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.core.errors import ApiError
from service.core.security import Principal
from service.registry.base import utcnow
from service.registry.models import IdempotentRequest

HEADER = "Idempotency-Key"
PENDING = 0  # the status of a reservation whose request is still running
STALE_AFTER_S = 600.0

IdempotencyKey = Annotated[
    str | None,
    Header(
        alias=HEADER,
        min_length=1,
        max_length=200,
        description="Any unique string (a UUID): a retry with the same key gets the first answer again "
        "and creates nothing.",
    ),
]


def fingerprint(*parts: Any) -> str:
    """What identifies the request a key was first used with (its body, fields, file hashes)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


@dataclass
class Idempotency:
    """One request's use of a key; ``replay`` is the stored answer when the request was made before."""

    session: Session
    row: IdempotentRequest | None
    replay: JSONResponse | None = None
    _done: bool = field(default=False)

    def complete(self, status: int, body: dict[str, Any]) -> None:
        """Store the answer, in the caller's transaction (commit it with what it created)."""
        if self.row is not None:
            self.row.status = status
            self.row.body = body
            self._done = True


def _owner(principal: Principal) -> str:
    return "dev" if principal.key_id is None else f"key:{principal.key_id}"


def _find(session: Session, owner: str, key: str, scope: str) -> IdempotentRequest | None:
    return session.scalars(
        select(IdempotentRequest).where(
            IdempotentRequest.owner == owner, IdempotentRequest.key == key, IdempotentRequest.scope == scope
        )
    ).first()


def _stale(row: IdempotentRequest) -> bool:
    created = row.created_at if row.created_at.tzinfo else row.created_at.replace(tzinfo=utcnow().tzinfo)
    return utcnow() - created > timedelta(seconds=STALE_AFTER_S)


def _reserve(
    session: Session, owner: str, key: str, scope: str, print_: str
) -> IdempotentRequest | JSONResponse:
    for _ in range(3):
        existing = _find(session, owner, key, scope)
        if existing is not None:
            if existing.fingerprint != print_:
                raise ApiError(
                    422, "idempotency_key_reused", f"{HEADER} {key!r} was first sent with a different request"
                )
            if existing.status != PENDING:
                return JSONResponse(existing.body, existing.status, headers={"Idempotent-Replayed": "true"})
            if not _stale(existing):
                raise ApiError(
                    409, "idempotency_in_progress", f"a request with {HEADER} {key!r} is still running; retry"
                )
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
    raise ApiError(409, "idempotency_in_progress", f"a request with {HEADER} {key!r} is still running; retry")


@contextmanager
def idempotent(
    session: Session, principal: Principal, key: str | None, scope: str, print_: str
) -> Iterator[Idempotency]:
    """Reserve ``key`` for this request (nothing to do without one). The caller returns ``replay`` when
    it is set, else does its work and calls ``complete`` before its final commit; if the work fails, or
    ends without ``complete``, the reservation is released."""
    if key is None:
        yield Idempotency(session, None)
        return
    owner = _owner(principal)
    reserved = _reserve(session, owner, key, scope, print_)
    if isinstance(reserved, JSONResponse):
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
