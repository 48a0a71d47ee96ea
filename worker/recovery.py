"""Start-up sweep: the registry, not the broker, says which stages still need a worker.

kombu's SQLite transport keeps unacknowledged messages in the consuming process's memory, so a
worker killed with SIGKILL takes its messages with it. On start every worker therefore hands the
broker one job per policy that has queued or running stages; the job itself sorts out order, leases
and orphaned attempts, so a message too many is harmless.
"""

from __future__ import annotations

from sqlalchemy import func, select

from service.core.config import Settings
from service.registry.models import Stage
from service.registry.session import session_factory
from worker.pipeline import PENDING


def pending_stages(settings: Settings) -> list[int]:
    """The lowest pending stage of every policy that has one."""
    with session_factory(settings.database_url)() as session:
        lowest = (
            select(Stage.policy_id, func.min(Stage.index).label("index"))
            .where(Stage.status.in_(PENDING))
            .group_by(Stage.policy_id)
            .subquery()
        )
        return list(
            session.scalars(
                select(Stage.id)
                .join(lowest, (Stage.policy_id == lowest.c.policy_id) & (Stage.index == lowest.c.index))
                .order_by(Stage.policy_id)
            )
        )
