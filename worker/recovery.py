"""Start-up sweep: the registry, not the broker, says which stages still need a worker.

kombu's SQLite transport keeps unacknowledged messages in the consuming process's memory, so a
worker killed with SIGKILL takes its messages with it. On start every worker therefore hands the
broker one job per policy that has queued or running stages, and every other job (pre-training,
evaluation) that is queued or whose worker's lease lapsed; the jobs themselves sort out order,
leases and orphaned attempts, so a message too many is harmless.
"""

from __future__ import annotations

import time

from service.core.config import Settings
from service.registry import jobs, stages
from service.registry.jobs import JobKind
from service.registry.session import session_factory


def pending_stages(settings: Settings) -> list[int]:
    """The lowest pending stage of every policy that has one."""
    with session_factory(settings.database_url)() as session:
        return stages.lowest_pending(session)


def orphaned_jobs(settings: Settings) -> list[tuple[JobKind, int]]:
    """The jobs of every kind that need a worker: queued, or running under a lapsed lease."""
    with session_factory(settings.database_url)() as session:
        return [(kind, job_id) for kind in JobKind for job_id in jobs.orphaned(session, kind, time.time())]
