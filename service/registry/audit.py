"""The audit log: who changed what, one row per state-changing request, written in the transaction of
the change itself (so a change and its entry commit or roll back together)."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from service.registry.models import AuditEntry


def record(
    session: Session, actor: str, action: str, target: str, actor_key_id: int | None = None, **details: Any
) -> None:
    """Add one entry (not committed)."""
    session.add(
        AuditEntry(actor_key_id=actor_key_id, actor=actor, action=action, target=target, details=details)
    )
