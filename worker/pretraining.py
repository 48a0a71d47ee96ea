"""Pre-training jobs: a new base policy (stage 0) trained from the job's uploaded datasets, as
``clare pretrain`` trains it, then recorded as a new policy at version 0.

The worker holds the job's lease (``worker.jobs``): a second delivery of a job that is being run is
refused, and a job whose worker died is taken over once the lease lapses (the sweeps re-send it). Its
monitor writes the progress to the job's row and renews the lease. The run checkpoints into the
worker's scratch area every ``checkpoint_every`` steps, so a job taken over on the same machine
resumes where the last attempt stopped (``clare.policy.training.Trainer.resume``) instead of starting
over. Nothing is recorded until the base is saved and stored; a failure leaves the job failed with
the reason and no policy.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import torch
from sqlalchemy.orm import Session, sessionmaker

from clare.continual import ClareConfig
from clare.continual.checkpoint import import_base
from clare.data.frames import ActionChunkFrames
from clare.policy import FlowMatchingPolicy, NormalizationStats, PolicyConfig
from clare.policy.training import Trainer, last_checkpoint
from service.core.config import Settings
from service.jobs.pretraining import PretrainingPlan, read_datasets, training_dataset
from service.registry import audit, jobs, policies
from service.registry.jobs import JobKind
from service.registry.policies import PolicyExists
from service.registry.session import session_factory
from service.registry.transitions import Progress
from service.store import ArtifactStore, make_store, put_directory
from worker.device import resolve_device
from worker.jobs import claim, job_monitor
from worker.lease import LeaseLost
from worker.monitor import Cancelled, JobMonitor

log = logging.getLogger("clare.worker.pretraining")


def run_dir_of(settings: Settings, job_id: int) -> Path:
    """Where job ``job_id`` trains and checkpoints; kept across attempts, removed when it ends."""
    return settings.scratch_dir / f"pretraining-{job_id}"


def run_pretraining_job(
    job_id: int, settings: Settings, *, store: ArtifactStore | None = None, progress_interval_s: float = 1.0
) -> str | None:
    """Train the job's base and create its policy; the policy's name, or None if the job had finished."""
    sessions = session_factory(settings.database_url)
    store = store or make_store(settings)
    with sessions() as session:
        job = jobs.get(session, job_id, JobKind.PRETRAINING)
        if job is None:
            return None
        plan = PretrainingPlan.from_dict(job.params["plan"])
    lease = claim(sessions, job_id, settings.stage_lease_s)
    if lease is None:
        log.info("pre-training job %s is finished or held by another worker", job_id)
        return None
    run_dir = run_dir_of(settings, job_id)
    try:
        with job_monitor(sessions, job_id, lease, progress_interval_s) as monitor:
            name = _train_and_record(
                sessions, store, job_id, monitor, plan, run_dir, resolve_device(settings.worker_device)
            )
    except (LeaseLost, Cancelled) as error:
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
    job_id: int,
    monitor: JobMonitor,
    plan: PretrainingPlan,
    run_dir: Path,
    device: torch.device,
) -> str:
    inputs = run_dir / "inputs"
    inputs.mkdir(parents=True, exist_ok=True)
    paths = []
    for index, stored in enumerate(plan.datasets):
        path = inputs / f"{index}{stored.suffix}"
        with store.open(stored.key) as source, path.open("wb") as out:
            shutil.copyfileobj(source, out, 1 << 20)
        paths.append(path)
    dataset = training_dataset(read_datasets(paths, plan, inputs), plan)
    train = plan.train_config()
    config = PolicyConfig.preset(plan.preset, dataset.schema, **plan.overrides)
    frames = ActionChunkFrames(dataset, config.chunk_size)
    if last_checkpoint(run_dir) is not None:
        trainer = Trainer.resume(run_dir, frames, train, device)
        log.info("%s resumes at step %s", monitor.what, trainer.step)
    else:
        policy = FlowMatchingPolicy(config, NormalizationStats.from_dataset(dataset)).to(device)
        trainer = Trainer(policy, frames, train, run_dir)
    _train(monitor, trainer)
    monitor.set_phase("saving")
    finished = trainer.finish()
    model = import_base(
        finished, run_dir / "base", lambda: ClareConfig.preset(plan.clare_preset, **plan.clare_overrides)
    )
    base_key = put_directory(store, run_dir / "base")
    with sessions() as session:
        if not monitor.lease.holds(session):  # no other worker records this job's policy
            raise LeaseLost(f"{monitor.what}: its lease passed to another worker")
        try:
            policy = policies.create(session, plan.name, plan.description, model, base_key)
        except PolicyExists as error:
            session.rollback()
            raise RuntimeError(f"{error}: it was created meanwhile; nothing was recorded") from error
        loss = trainer.curve[-1][1] if trainer.curve else None
        jobs.finish(
            session,
            job_id,
            {"policy": plan.name, "steps": trainer.step, "final_loss": loss},
            Progress("done", trainer.step, trainer.step, loss, 0.0),
            policy_id=policy.id,
        )
        audit.record(session, "worker", "policy.create", plan.name, origin="pretraining", pretraining=job_id)
        session.commit()
    log.info("%s created policy %s", monitor.what, plan.name)
    return plan.name


def _train(monitor: JobMonitor, trainer: Trainer) -> None:
    """Trainer.run's loop (the same steps and checkpoints), with its progress reported to ``monitor``."""
    total = trainer.config.steps
    trainer.policy.train()
    start_step = trainer.step
    losses: list[float] = []
    while trainer.step < total:
        losses.append(trainer.train_step())
        if trainer.step % trainer.config.checkpoint_every == 0:
            trainer.save_checkpoint()
        monitor.progress("pretrain", trainer.step, total, float(sum(losses[-10:]) / len(losses[-10:])))
    if trainer.step > start_step:
        trainer.save_checkpoint()
    trainer.policy.eval()
