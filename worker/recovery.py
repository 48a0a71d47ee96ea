"""Start-up sweep: the registry, not the broker, says which stages still need a worker.

kombu's SQLite transport keeps unacknowledged messages in the consuming process's memory, so a
worker killed with SIGKILL takes its messages with it. On start every worker therefore hands the
broker one job per policy that has queued or running stages, and every pre-training job that is
queued or whose worker's lease lapsed; the jobs themselves sort out order, leases and orphaned
attempts, so a message too many is harmless.
"""

from __future__ import annotations

import time

from service.core.config import Settings
from service.registry import jobs, lifecycle
from service.registry.jobs import JobKind
from service.registry.session import session_factory


def pending_stages(settings: Settings) -> list[int]:
    """The lowest pending stage of every policy that has one."""
    with session_factory(settings.database_url)() as session:
        return lifecycle.lowest_pending(session)


def orphaned_pretraining(settings: Settings) -> list[int]:
    """Pre-training jobs that need a worker: queued, or running under a lapsed lease."""
    with session_factory(settings.database_url)() as session:
        return jobs.orphaned(session, JobKind.PRETRAINING, time.time())
