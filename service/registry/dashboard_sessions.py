"""Dashboard sign-ins in the registry: the sha256 of a session's random token, the key it was opened
with and when it lapses (service.dashboard.sessions makes the tokens and reads them back)."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from service.registry.models import ApiKey, DashboardSession


def open_session(session: Session, token_hash: str, key_id: int, expires_at: datetime, now: datetime) -> None:
    """Record a new sign-in, and forget those that lapsed before ``now`` (not committed)."""
    session.execute(delete(DashboardSession).where(DashboardSession.expires_at < now))
    session.add(DashboardSession(token_hash=token_hash, key_id=key_id, expires_at=expires_at))


def key_of(session: Session, token_hash: str) -> tuple[ApiKey, datetime] | None:
    """The unrevoked key a sign-in was opened with, and when the sign-in lapses."""
    row = session.execute(
        select(ApiKey, DashboardSession.expires_at)
        .join(DashboardSession, DashboardSession.key_id == ApiKey.id)
        .where(DashboardSession.token_hash == token_hash, ApiKey.revoked_at.is_(None))
    ).first()
    return None if row is None else (row[0], row[1])


def close_session(session: Session, token_hash: str) -> None:
    session.execute(delete(DashboardSession).where(DashboardSession.token_hash == token_hash))
