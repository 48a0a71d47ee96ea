"""Server-side dashboard sessions: signing in with an API key opens a session whose random token, not
the key, goes into the cookie; only the token's sha256 is stored. A session ends at sign-out, when it
lapses (12 hours) or when its key is revoked, so a stolen cookie is worth less than a stolen key and
can be cut off without rotating the key."""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Callable
from datetime import timedelta

from sqlalchemy.orm import Session

from service.core.security import Principal
from service.registry import dashboard_sessions
from service.registry.keys import as_principal
from service.registry.models import utcnow

SESSION_S = 12 * 3600


def _hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def open_session(sessions: Callable[[], Session], principal: Principal) -> str:
    """A new session for ``principal`` (who signed in with a key); returns the cookie's token."""
    assert principal.key_id is not None, "only a real key can open a session"
    token = secrets.token_urlsafe(32)
    with sessions() as session:
        now = utcnow()
        dashboard_sessions.open_session(
            session, _hash(token), principal.key_id, now + timedelta(seconds=SESSION_S), now
        )
        session.commit()
    return token


def principal_of(sessions: Callable[[], Session], token: str) -> Principal | None:
    """Who the session ``token`` belongs to; None when it is unknown, lapsed, or its key was revoked."""
    with sessions() as session:
        found = dashboard_sessions.key_of(session, _hash(token))
    if found is None:
        return None
    key, expires_at = found
    if expires_at.tzinfo is None:  # SQLite hands back naive UTC
        expires_at = expires_at.replace(tzinfo=utcnow().tzinfo)
    if expires_at <= utcnow():
        return None
    return as_principal(key)


def close_session(sessions: Callable[[], Session], token: str) -> None:
    with sessions() as session:
        dashboard_sessions.close_session(session, _hash(token))
        session.commit()
