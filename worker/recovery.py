"""Start-up sweep: the registry, not the broker, says which stages still need a worker.

kombu's SQLite transport keeps unacknowledged messages in the consuming process's memory, so a
worker killed with SIGKILL takes its messages with it. On start every worker therefore hands the
broker one job per policy that has queued or running stages, and every other job (pre-training,
evaluation) that is queued or whose worker's lease lapsed; the jobs themselves sort out order,
leases and orphaned attempts, so a message too many is harmless. It also deletes the last checkpoint
blob of any stage whose worker was killed after finishing it but before deleting that blob.
"""

from __future__ import annotations

import time

from service.core.config import Settings
from service.registry import jobs, stages
from service.registry.jobs import JobKind
from service.registry.session import session_factory
from service.store import ArtifactStore


def pending_stages(settings: Settings) -> list[int]:
    """The lowest pending stage of every policy that has one."""
    with session_factory(settings.database_url)() as session:
        return stages.lowest_pending(session)


def orphaned_jobs(settings: Settings) -> list[tuple[JobKind, int]]:
    """The jobs of every kind that need a worker: queued, or running under a lapsed lease."""
    with session_factory(settings.database_url)() as session:
        return [(kind, job_id) for kind in JobKind for job_id in jobs.orphaned(session, kind, time.time())]


def drop_finished_strays(settings: Settings, store: ArtifactStore) -> list[int]:
    """Delete the stray checkpoints that stages no longer pending still name; the stages' ids."""
    with session_factory(settings.database_url)() as session:
        strays = stages.finished_strays(session)
        for stage_id, key in strays:
            store.delete(key)
            stages.clear_stray(session, stage_id, key)
        session.commit()
    return [stage_id for stage_id, _ in strays]
