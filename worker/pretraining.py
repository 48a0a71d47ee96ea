"""Pre-training jobs: a new base policy (stage 0) trained from the job's uploaded datasets, as
``clare pretrain`` trains it, then recorded as a new policy at version 0.

The worker holds the job under a lease (``worker.job_lease``): a second delivery of a job that is
being run is refused, and a job whose worker died is taken over once the lease lapses (the start-up
sweep re-sends it). Progress goes to the job's row at most once a second; the run checkpoints into
the worker's scratch area every ``checkpoint_every`` steps, so a job taken over on the same machine
resumes where the last attempt stopped (``clare.policy.training.Trainer.resume``) instead of starting
over. Nothing is recorded until the base is saved and stored; a failure leaves the job failed with
the reason and no policy.
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from pathlib import Path

import torch
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from clare.continual import ClareConfig
from clare.continual.checkpoint import import_base
from clare.data.frames import ActionChunkFrames
from clare.policy import FlowMatchingPolicy, NormalizationStats, PolicyConfig
from clare.policy.training import TrainConfig, Trainer, last_checkpoint
from service.core.config import Settings
from service.pretraining import PretrainingPlan, read_datasets, training_dataset
from service.registry import jobs
from service.registry.lifecycle import StageProgress
from service.registry.models import AuditEntry, Job, Policy
from service.registry.session import session_factory
from service.store import ArtifactStore, make_store, put_directory
from worker.device import resolve_device
from worker.job_lease import JobLease
from worker.monitor import LeaseLost

log = logging.getLogger("clare.worker.pretraining")
PROGRESS_EVERY_S = 1.0


def run_dir_of(settings: Settings, job_id: int) -> Path:
    """Where job ``job_id`` trains and checkpoints; kept across attempts, removed when it ends."""
    return settings.scratch_dir / f"pretraining-{job_id}"


def run_pretraining_job(job_id: int, settings: Settings, *, store: ArtifactStore | None = None) -> str | None:
    """Train the job's base and create its policy; the policy's name, or None if the job had finished."""
    sessions = session_factory(settings.database_url)
    store = store or make_store(settings)
    lease = JobLease(sessions, job_id, settings.stage_lease_s)
    with sessions() as session:
        job = session.get(Job, job_id)
        if job is None:
            return None
        plan = PretrainingPlan.from_dict(job.params["plan"])
    if not lease.claim():
        log.info("pre-training job %s is finished or held by another worker", job_id)
        return None
    run_dir = run_dir_of(settings, job_id)
    try:
        with lease:
            name = _train_and_record(
                sessions, store, lease, plan, run_dir, resolve_device(settings.worker_device)
            )
    except LeaseLost as error:
        log.warning("pre-training job %s stopped: %s", job_id, error)
        return None
    except Exception as error:
        log.exception("pre-training job %s failed", job_id)
        with sessions() as session:
            jobs.fail(session, job_id, f"{type(error).__name__}: {error}")
            session.commit()
        shutil.rmtree(run_dir, ignore_errors=True)
        return None
    shutil.rmtree(run_dir, ignore_errors=True)
    return name


def _train_and_record(
    sessions: sessionmaker[Session],
    store: ArtifactStore,
    lease: JobLease,
    plan: PretrainingPlan,
    run_dir: Path,
    device: torch.device,
) -> str:
    job_id = lease.job_id
    inputs = run_dir / "inputs"
    inputs.mkdir(parents=True, exist_ok=True)
    paths = []
    for index, stored in enumerate(plan.datasets):
        path = inputs / f"{index}{stored.suffix}"
        with store.open(stored.key) as source, path.open("wb") as out:
            shutil.copyfileobj(source, out, 1 << 20)
        paths.append(path)
    _report(sessions, lease, "loading", 0, 0, math.nan, None)
    dataset = training_dataset(read_datasets(paths, plan, inputs), plan)
    train = TrainConfig(
        steps=plan.steps,
        batch_size=plan.batch_size,
        lr=plan.lr,
        seed=plan.seed,
        checkpoint_every=plan.checkpoint_every,
    )
    config = PolicyConfig.preset(plan.preset, dataset.schema, **plan.overrides)
    frames = ActionChunkFrames(dataset, config.chunk_size)
    if last_checkpoint(run_dir) is not None:
        trainer = Trainer.resume(run_dir, frames, train, device)
        log.info("pre-training job %s resumes at step %s", job_id, trainer.step)
    else:
        policy = FlowMatchingPolicy(config, NormalizationStats.from_dataset(dataset)).to(device)
        trainer = Trainer(policy, frames, train, run_dir)
    _train(sessions, lease, trainer)
    _report(sessions, lease, "saving", 0, 0, math.nan, None)
    finished = trainer.finish()
    model = import_base(
        finished, run_dir / "base", lambda: ClareConfig.preset(plan.clare_preset, **plan.clare_overrides)
    )
    base_key = put_directory(store, run_dir / "base")
    with sessions() as session:
        policy = Policy(
            name=plan.name,
            description=plan.description,
            feature_schema=model.base.config.schema.to_dict(),
            policy_config={"policy": model.base.config.to_dict(), "clare": model.config.to_dict()},
            base_artifact=base_key,
            current_version=0,
        )
        lease.renew(session)  # still ours: no other worker records this job's policy
        session.add(policy)
        try:
            session.flush()
        except IntegrityError as error:
            session.rollback()
            raise RuntimeError(
                f"a policy named {plan.name!r} was created meanwhile; nothing was recorded"
            ) from error
        loss = trainer.curve[-1][1] if trainer.curve else None
        jobs.finish(
            session,
            job_id,
            {"policy": plan.name, "steps": trainer.step, "final_loss": loss},
            policy_id=policy.id,
            progress=StageProgress("done", trainer.step, trainer.step, loss, 0.0).to_dict(),
        )
        session.add(
            AuditEntry(
                actor="worker", action="policy.create", target=plan.name, details={"pretraining": job_id}
            )
        )
        session.commit()
    log.info("pre-training job %s created policy %s", job_id, plan.name)
    return plan.name


def _train(sessions: sessionmaker[Session], lease: JobLease, trainer: Trainer) -> None:
    """Trainer.run's loop (the same steps and checkpoints), with progress written to the job's row."""
    total = trainer.config.steps
    trainer.policy.train()
    started, start_step, last = time.monotonic(), trainer.step, 0.0
    losses: list[float] = []
    while trainer.step < total:
        lease.check()
        losses.append(trainer.train_step())
        if trainer.step % trainer.config.checkpoint_every == 0:
            trainer.save_checkpoint()
        now = time.monotonic()
        if now - last >= PROGRESS_EVERY_S or trainer.step == total:
            last = now
            rate = (trainer.step - start_step) / max(now - started, 1e-9)
            eta = (total - trainer.step) / rate if rate > 0 else None
            _report(
                sessions,
                lease,
                "pretrain",
                trainer.step,
                total,
                float(sum(losses[-10:]) / len(losses[-10:])),
                eta,
            )
    if trainer.step > start_step:
        trainer.save_checkpoint()
    trainer.policy.eval()


def _report(
    sessions: sessionmaker[Session],
    lease: JobLease,
    phase: str,
    step: int,
    total: int,
    loss: float,
    eta_s: float | None,
) -> None:
    """Write the job's progress, renewing its lease on the way (LeaseLost if it is no longer ours)."""
    progress = StageProgress(phase, step=step, total=total, loss=loss, eta_s=eta_s).to_dict()
    with sessions() as session:
        lease.renew(session)
        jobs.report_progress(session, lease.job_id, progress)
        session.commit()
