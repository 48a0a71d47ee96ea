"""The audit log: who changed what, one row per state-changing request, written in the transaction of
the change itself (so a change and its entry commit or roll back together)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.registry.models import AuditEntry

CREATING = ("policy.create", "policy.import_export")  # the actions that make a policy


def record(
    session: Session, actor: str, action: str, target: str, actor_key_id: int | None = None, **details: Any
) -> None:
    """Add one entry (not committed)."""
    session.add(
        AuditEntry(actor_key_id=actor_key_id, actor=actor, action=action, target=target, details=details)
    )


def creation(session: Session, target: str) -> AuditEntry | None:
    """The entry that recorded how the policy named ``target`` came to be (created, imported or
    pre-trained); None when none was recorded. Policies are never deleted, so a name has one."""
    statement = (
        select(AuditEntry)
        .where(AuditEntry.target == target, AuditEntry.action.in_(CREATING))
        .order_by(AuditEntry.id)
        .limit(1)
    )
    return session.scalars(statement).first()
