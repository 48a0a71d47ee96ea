"""What every job's row shares, a stage's or one of the ``jobs`` table's: the progress record it
reports, and the one way its status moves.

A move is one conditional UPDATE of the row: it happens only when the row is in one of the statuses
it may leave, so of two parties racing (a worker publishing, an operator cancelling) exactly one wins,
the one whose UPDATE matched. It takes the caller's session and never commits, so a move shares a
transaction with what belongs to it (an audit entry, the policy's new version).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from sqlalchemy import update
from sqlalchemy.orm import Session


@dataclass(frozen=True)
class Progress:
    """Where a job is: ``step`` of ``total`` in ``phase`` (a stage's: queued, loading, adapters,
    discriminators, saving, ready, failed, cancelled; a pre-training job's: queued, loading, pretrain,
    saving, done, failed; an evaluation's: queued, loading, rollouts, done, failed), the latest loss
    and the seconds left in the phase. A phase without steps has step and total 0."""

    phase: str
    step: int = 0
    total: int = 0
    loss: float | None = None
    eta_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The row's ``progress`` (JSON): a loss that is not finite is None, the ETA in hundredths."""
        finite = self.loss is not None and math.isfinite(self.loss)
        return {
            "phase": self.phase,
            "step": self.step,
            "total": self.total,
            "loss": self.loss if finite else None,
            "eta_s": None if self.eta_s is None else round(self.eta_s, 2),
        }

    @classmethod
    def from_dict(cls, stored: Mapping[str, Any] | None, status: str) -> Progress:
        """A row's ``progress`` read back; a row without one is in the phase its status names."""
        stored = stored or {}
        return cls(
            phase=str(stored.get("phase") or status),
            step=int(stored.get("step") or 0),
            total=int(stored.get("total") or 0),
            loss=stored.get("loss"),
            eta_s=stored.get("eta_s"),
        )


def move(session: Session, table: Any, row_id: int, allowed: tuple[StrEnum, ...], **values: Any) -> bool:
    """One conditional UPDATE of ``table``'s row ``row_id`` (a model with ``id`` and ``status``): True
    when it was in one of ``allowed`` and now has ``values``."""
    moved = session.execute(
        update(table).where(table.id == row_id, table.status.in_(allowed)).values(**values)
    )
    return bool(moved.rowcount)
