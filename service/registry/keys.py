"""API keys in the registry: bearer secrets shown once, of which only the sha256 is stored, beside
the prefix people tell keys apart by, the role and a name; revoking a key keeps its row (the audit
log names it). ``KeyCache`` remembers recent lookups, so each act skips a database round trip."""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from clare_client.protocol import Role
from service.core.errors import registry_unreachable
from service.core.security import Principal, hash_key
from service.registry.models import ApiKey, utcnow
from service.registry.paging import EVERYTHING, Window

KEY_PREFIX = "clare_"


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


def create_api_key(session: Session, role: Role | str, name: str = "") -> tuple[ApiKey, str]:
    """A new key row (flushed, not committed) and the plaintext key, which is never stored."""
    plaintext = KEY_PREFIX + secrets.token_urlsafe(32)
    return create(session, hash_key(plaintext), plaintext[:12], Role(role).value, name), plaintext


def as_principal(row: ApiKey) -> Principal:
    """Who calls with the key of ``row``."""
    return Principal(key_id=row.id, role=Role(row.role), name=row.name or row.prefix)


class KeyCache:
    """Remembers recent key lookups for ``ttl_s`` so each act request skips a database round trip;
    a revocation through this process clears it, one elsewhere takes effect within ``ttl_s``."""

    MISS: Any = object()

    def __init__(self, ttl_s: float = 5.0) -> None:
        self.ttl_s = ttl_s
        self._entries: dict[str, tuple[float, Principal | None]] = {}
        self._lock = threading.Lock()

    def cached(self, key: str) -> Principal | None | Any:
        """The remembered answer for ``key``, or ``MISS`` when the database must be asked."""
        with self._lock:
            hit = self._entries.get(hash_key(key))
        if hit is not None and time.monotonic() - hit[0] < self.ttl_s:
            return hit[1]
        return self.MISS

    def lookup(self, session_factory: Callable[[], Session], key: str) -> Principal | None:
        """The key's principal from the registry. While the registry cannot be reached, a key this
        process has admitted before is admitted as it was (robots keep acting through an outage); any
        other key gets the database's error, which the API answers with a retryable 503."""
        digest = hash_key(key)
        now = time.monotonic()
        try:
            with session_factory() as session:
                row = by_hash(session, digest)
                principal = as_principal(row) if row is not None and row.revoked_at is None else None
        except SQLAlchemyError as error:
            with self._lock:
                known = self._entries.get(digest)
            if known is None or known[1] is None or not registry_unreachable(error):
                raise
            return known[1]
        with self._lock:
            if len(self._entries) > 10_000:
                self._entries.clear()
            self._entries[digest] = (now, principal)
        return principal

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
