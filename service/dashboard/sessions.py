"""Server-side dashboard sessions: signing in with an API key opens a session whose random token, not
the key, goes into the cookie; only the token's sha256 is stored. A session ends at sign-out, when it
lapses (12 hours) or when its key is revoked, so a stolen cookie is worth less than a stolen key and
can be cut off without rotating the key."""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Callable
from datetime import timedelta

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from clare_client.protocol import Role
from service.core.security import Principal
from service.registry.base import utcnow
from service.registry.models import ApiKey, DashboardSession

SESSION_S = 12 * 3600


def _hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def open_session(sessions: Callable[[], Session], principal: Principal) -> str:
    """A new session for ``principal`` (who signed in with a key); returns the cookie's token."""
    assert principal.key_id is not None, "only a real key can open a session"
    token = secrets.token_urlsafe(32)
    with sessions() as session:
        now = utcnow()
        session.execute(delete(DashboardSession).where(DashboardSession.expires_at < now))
        session.add(
            DashboardSession(
                token_hash=_hash(token),
                key_id=principal.key_id,
                expires_at=now + timedelta(seconds=SESSION_S),
            )
        )
        session.commit()
    return token


def principal_of(sessions: Callable[[], Session], token: str) -> Principal | None:
    """Who the session ``token`` belongs to; None when it is unknown, lapsed, or its key was revoked."""
    with sessions() as session:
        row = session.execute(
            select(ApiKey, DashboardSession.expires_at)
            .join(DashboardSession, DashboardSession.key_id == ApiKey.id)
            .where(DashboardSession.token_hash == _hash(token), ApiKey.revoked_at.is_(None))
        ).first()
    if row is None:
        return None
    key, expires_at = row
    if expires_at.tzinfo is None:  # SQLite hands back naive UTC
        expires_at = expires_at.replace(tzinfo=utcnow().tzinfo)
    if expires_at <= utcnow():
        return None
    return Principal(key_id=key.id, role=Role(key.role), name=key.name or key.prefix)


def close_session(sessions: Callable[[], Session], token: str) -> None:
    with sessions() as session:
        session.execute(delete(DashboardSession).where(DashboardSession.token_hash == _hash(token)))
        session.commit()
