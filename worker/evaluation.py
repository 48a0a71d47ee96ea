"""Evaluation jobs: simulated rollouts of one policy version on every task it has learned, stored as
r[n][m] (task learned at stage n, after stage m). A re-run of the same (n, m) replaces the old row."""

from __future__ import annotations

import logging

import numpy as np
from sqlalchemy import delete
from sqlalchemy.orm import Session, sessionmaker

from service.core.config import Settings
from service.evaluations import EvaluationError, plan_evaluation
from service.jobs import EvaluationRequest
from service.registry import jobs
from service.registry.models import Evaluation, Policy
from service.registry.session import session_factory
from service.store import ArtifactStore, make_store
from service.versions import VersionLoader
from worker.device import resolve_device
from worker.pipeline import worker_cache_dir

log = logging.getLogger("clare.worker.evaluation")


def run_evaluation_job(
    request: EvaluationRequest, settings: Settings, *, store: ArtifactStore | None = None
) -> dict[int, float]:
    """Success rate per learned stage n, for version ``request.version``; also written to the registry,
    and to the request's job row (running, then done with the rates, or failed with the reason)."""
    sessions = session_factory(settings.database_url)
    if request.job_id is not None:
        with sessions() as session:
            jobs.start(session, request.job_id)
            session.commit()
    try:
        rates = _evaluate(request, settings, sessions, store)
    except Exception as error:
        if request.job_id is not None:
            with sessions() as session:
                jobs.fail(session, request.job_id, f"{type(error).__name__}: {error}")
                session.commit()
        raise
    if request.job_id is not None:
        with sessions() as session:
            jobs.finish(
                session, request.job_id, {"success_rates": {str(n): rate for n, rate in rates.items()}}
            )
            session.commit()
    return rates


def _evaluate(
    request: EvaluationRequest,
    settings: Settings,
    sessions: sessionmaker[Session],
    store: ArtifactStore | None,
) -> dict[int, float]:
    from clare.sim.rollout import Evaluator, PolicyChunks

    with sessions() as session:
        policy = session.get(Policy, request.policy_id)
        if policy is None:
            raise EvaluationError("unknown_policy", f"policy {request.policy_id} does not exist")
        plan = plan_evaluation(session, policy, request.version)
        session.expunge(policy)
    versions = VersionLoader(sessions, store or make_store(settings), worker_cache_dir(settings))
    model = versions.load(policy.id, plan.version).to(resolve_device(settings.worker_device))
    specs = [spec for learned in plan.learned for spec in learned.tasks]
    log.info("evaluating %s version %s on %s", policy.name, plan.version, [s.name for s in specs])
    with Evaluator(plan.obs, workers=1, max_envs=16, max_steps=request.max_steps) as evaluator:
        results = evaluator.evaluate(
            PolicyChunks(model), specs, request.rollouts, progress=False, seed=request.seed
        )
    rates = {
        learned.stage: float(np.mean([results[spec.name].success_rate for spec in learned.tasks]))
        for learned in plan.learned
    }
    with sessions() as session:
        for learned in plan.learned:
            session.execute(
                delete(Evaluation).where(
                    Evaluation.policy_id == policy.id,
                    Evaluation.task_index == learned.stage,
                    Evaluation.stage_index == plan.version,
                )
            )
            session.add(
                Evaluation(
                    policy_id=policy.id,
                    task=learned.label,
                    task_index=learned.stage,
                    stage_index=plan.version,
                    success_rate=rates[learned.stage],
                    rollouts=request.rollouts * len(learned.tasks),
                )
            )
        session.commit()
    return rates
