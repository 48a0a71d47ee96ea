"""API keys in the registry: only each key's sha256 is stored, beside the prefix people tell keys
apart by, its role and name; revoking a key keeps its row (the audit log names it)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.registry.models import ApiKey, utcnow
from service.registry.paging import EVERYTHING, Window


def create(session: Session, key_hash: str, prefix: str, role: str, name: str) -> ApiKey:
    """A new key row (added and flushed)."""
    row = ApiKey(key_hash=key_hash, prefix=prefix, role=role, name=name)
    session.add(row)
    session.flush()
    return row


def revoke(session: Session, key_id: int) -> ApiKey | None:
    """Key ``key_id``, revoked now unless it was already; None when there is no such key."""
    row = session.get(ApiKey, key_id)
    if row is not None and row.revoked_at is None:
        row.revoked_at = utcnow()
    return row


def by_hash(session: Session, key_hash: str) -> ApiKey | None:
    return session.scalars(select(ApiKey).where(ApiKey.key_hash == key_hash)).first()


def listed(session: Session, window: Window = EVERYTHING) -> list[ApiKey]:
    return list(session.scalars(window.apply(select(ApiKey).order_by(ApiKey.id))))
