"""Worker heartbeats: which workers run, what they consume, and whether they reach the broker.

Every worker writes its row every ``CLARE_WORKER_HEARTBEAT_S`` seconds (``worker.heartbeat``) and
deletes it when it stops cleanly. A row not written for ``STALE_BEATS`` intervals is a dead worker
(killed, or hung); one written with ``connected`` false is a worker that lost its broker. The API's
/readyz reads them (``assess``): not ready while some job queue has no live, connected consumer;
degraded while every queue has one but a worker seen within ``FORGET_S`` is dead or disconnected.
Rows older than that are deleted by the next heartbeat of any worker. The functions take the caller's
session and never commit.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from service.registry.models import WorkerHeartbeat

STALE_BEATS = 3
FORGET_S = 3600.0


class WorkerState(StrEnum):
    LIVE = "live"
    DISCONNECTED = "disconnected"  # alive, but its broker cannot be reached
    DEAD = "dead"  # no heartbeat for STALE_BEATS intervals


@dataclass(frozen=True)
class WorkerView:
    name: str
    state: WorkerState
    queues: list[str]
    seen_s_ago: float


@dataclass(frozen=True)
class Readiness:
    """What the heartbeats say: the problems that make the deployment not ready (a queue nobody
    consumes), those that only degrade it (a worker gone while others cover its queues), the workers."""

    blocking: list[str]
    degrading: list[str]
    workers: list[WorkerView]


def beat(
    session: Session,
    name: str,
    *,
    pid: int,
    queues: list[str],
    connected: bool,
    started_at: float,
    now: float,
) -> None:
    """Record that worker ``name`` runs now; and forget workers silent for ``FORGET_S``."""
    session.merge(
        WorkerHeartbeat(
            name=name, pid=pid, queues=queues, connected=connected, started_at=started_at, seen_at=now
        )
    )
    session.execute(delete(WorkerHeartbeat).where(WorkerHeartbeat.seen_at < now - FORGET_S))


def forget(session: Session, name: str) -> None:
    """A worker that stops cleanly is no longer expected."""
    session.execute(delete(WorkerHeartbeat).where(WorkerHeartbeat.name == name))


def views(session: Session, now: float, heartbeat_s: float) -> list[WorkerView]:
    """Every worker seen within ``FORGET_S``, with its state."""
    rows = session.scalars(
        select(WorkerHeartbeat)
        .where(WorkerHeartbeat.seen_at >= now - FORGET_S)
        .order_by(WorkerHeartbeat.name)
    )
    return [
        WorkerView(
            row.name,
            WorkerState.DEAD
            if now - row.seen_at > STALE_BEATS * heartbeat_s
            else WorkerState.LIVE
            if row.connected
            else WorkerState.DISCONNECTED,
            list(row.queues),
            round(max(now - row.seen_at, 0.0), 1),
        )
        for row in rows
    ]


def assess(session: Session, queues: Iterable[str], now: float, heartbeat_s: float) -> Readiness:
    """Whether every one of ``queues`` has a live consumer, and which workers are dead or disconnected."""
    workers = views(session, now, heartbeat_s)
    live = {queue for w in workers if w.state == WorkerState.LIVE for queue in w.queues}
    blocking = [f"no live worker consumes the {queue!r} queue" for queue in queues if queue not in live]
    degrading = [
        f"worker {w.name} is {w.state} (last heartbeat {w.seen_s_ago:.0f} s ago)"
        for w in workers
        if w.state != WorkerState.LIVE
    ]
    return Readiness(blocking, degrading, workers)
