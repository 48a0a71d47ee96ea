"""Evaluation jobs: simulated rollouts of one policy version on every task it has learned, stored as
r[n][m] (task learned at stage n, after stage m). A re-run of the same (n, m) replaces the old row.

The job's row holds what to evaluate (the version, rollouts per task, steps per episode, the seed);
the worker holds its lease while it runs (``worker.jobs``), so a second delivery is refused and a job
whose worker died is run again by the next worker the sweeps send it to."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from service.core.config import Settings
from service.jobs.evaluations import EvaluationError, EvaluationPlan, plan_evaluation
from service.registry import evaluations, jobs, policies
from service.registry.jobs import JobKind
from service.registry.session import session_factory
from service.registry.transitions import Progress
from service.registry.versions import VersionLoader
from service.store import ArtifactStore, make_store
from worker.device import resolve_device
from worker.jobs import claim, job_monitor
from worker.lease import LeaseLost
from worker.monitor import Cancelled, JobMonitor
from worker.pipeline import worker_cache_dir

log = logging.getLogger("clare.worker.evaluation")


def run_evaluation_job(
    job_id: int, settings: Settings, *, store: ArtifactStore | None = None, progress_interval_s: float = 1.0
) -> dict[int, float] | None:
    """Success rate per learned stage n, for the job's version; also written to the registry, and to
    the job's row (done with the rates, or failed with the reason). None when the job had finished or
    another worker runs it."""
    sessions = session_factory(settings.database_url)
    with sessions() as session:
        job = jobs.get(session, job_id, JobKind.EVALUATION)
        if job is None:
            raise LookupError(f"evaluation job {job_id} does not exist")
        policy_id, params = job.policy_id, dict(job.params)
    lease = claim(sessions, job_id, settings.stage_lease_s)
    if lease is None:
        log.info("evaluation job %s is finished or held by another worker", job_id)
        return None
    try:
        with job_monitor(sessions, job_id, lease, progress_interval_s) as monitor:
            rates = _evaluate(sessions, policy_id, params, settings, store, monitor)
            with sessions() as session:
                if not lease.holds(session):
                    raise LeaseLost(f"{monitor.what}: its lease passed to another worker")
                result = {"success_rates": {str(n): rate for n, rate in rates.items()}}
                jobs.finish(session, job_id, result, Progress("done"))
                session.commit()
    except (LeaseLost, Cancelled) as error:
        log.warning("evaluation job %s stopped: %s", job_id, error)
        return None
    except Exception as error:
        with sessions() as session:
            jobs.fail(session, job_id, f"{type(error).__name__}: {error}")
            session.commit()
        raise
    return rates


def _evaluate(
    sessions: sessionmaker[Session],
    policy_id: int | None,
    params: dict[str, Any],
    settings: Settings,
    store: ArtifactStore | None,
    monitor: JobMonitor,
) -> dict[int, float]:
    from clare.sim.rollout import Evaluator, PolicyChunks

    plan, name = _plan(sessions, policy_id, int(params["version"]))
    versions = VersionLoader(sessions, store or make_store(settings), worker_cache_dir(settings))
    model = versions.load(plan.policy_id, plan.version).to(resolve_device(settings.worker_device))
    specs = [spec for learned in plan.learned for spec in learned.tasks]
    log.info("evaluating %s version %s on %s", name, plan.version, [s.name for s in specs])
    monitor.set_phase("rollouts")
    monitor.check()
    rollouts, max_steps = int(params["rollouts"]), int(params["max_steps"])
    with Evaluator(plan.obs, workers=1, max_envs=16, max_steps=max_steps) as evaluator:
        results = evaluator.evaluate(
            PolicyChunks(model), specs, rollouts, progress=False, seed=int(params.get("seed", 0))
        )
    monitor.check()
    rates = {
        learned.stage: float(np.mean([results[spec.name].success_rate for spec in learned.tasks]))
        for learned in plan.learned
    }
    with sessions() as session:
        for learned in plan.learned:
            evaluations.record(
                session,
                plan.policy_id,
                learned.stage,
                plan.version,
                learned.label,
                rates[learned.stage],
                rollouts * len(learned.tasks),
            )
        session.commit()
    return rates


def _plan(sessions: sessionmaker[Session], policy_id: int | None, version: int) -> tuple[EvaluationPlan, str]:
    with sessions() as session:
        policy = None if policy_id is None else policies.get(session, policy_id)
        if policy is None:
            raise EvaluationError("unknown_policy", f"policy {policy_id} does not exist")
        return plan_evaluation(session, policy, version), policy.name
