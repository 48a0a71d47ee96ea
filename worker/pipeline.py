"""The stage pipeline: train a policy's queued stages strictly in order and publish each one atomically.

A job names one stage, but the registry decides what runs: under the policy's lease the job trains
every queued stage of that policy, lowest index first, so duplicated, reordered or redelivered
messages are harmless. A job that finds the lease held simply ends (``busy``): the holder trains every
stage queued behind it, looking once more after it lets the lease go, and a holder that dies leaves a
lapsed lease that the periodic sweep (``worker.sweep``) finds. No job waits on the broker for a lease
(a delayed Celery retry), so a broker outage has nothing in flight to lose.

Each stage loads version n-1 from the artifact store, runs Algorithm 1, writes its artifacts, and
then one transaction records adapters, discriminators, z-scores and the stage record and moves the
policy to version n. Anything short of that leaves version n-1 serving.

A stage found ``running`` under a lapsed lease lost its worker; it runs again from version n-1 (the
model is reloaded), with adapter training resumed from the newest training checkpoint the dead
attempt saved (every ``stage_checkpoint_s``), until ``stage_max_attempts`` is spent; the dead
attempt's scratch directory on this machine is removed.

Registry writes (claim, publish, failure, lease release) are retried while the database cannot be
reached (``worker.retry``, up to ``registry_retry_s``). An attempt that still cannot reach it is not
marked failed, since the stage did nothing wrong: it stays ``running``, its checkpoint kept, its lease
lapses, and the periodic sweep of a live worker (``worker.sweep``) resumes it once the registry is back.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import torch
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from clare.continual import StageRecord, run_stage, save_stage
from clare.data import EpisodeDataset, FeatureSchema, load_dataset
from clare_client.protocol import FINAL, StageStatus
from service.core.config import Settings
from service.core.errors import registry_unreachable
from service.registry import datasets, leases, policies, stages
from service.registry.models import Dataset, Policy, Stage
from service.registry.modules import record_stage_modules
from service.registry.session import session_factory
from service.registry.transitions import Progress
from service.registry.versions import VersionLoader
from service.store import ArtifactStore, make_store, put_directory
from worker.checkpoints import StoredCheckpoint
from worker.device import resolve_device
from worker.lease import LeaseHolder, LeaseLost
from worker.monitor import Cancelled, JobMonitor
from worker.retry import with_registry_retry

log = logging.getLogger("clare.worker.pipeline")
T = TypeVar("T")


@dataclass(frozen=True)
class JobOutcome:
    """What one job did: the stages it finished (id -> final status); ``busy`` when another worker held
    the policy, which then trains them."""

    stage_id: int
    finished: dict[int, StageStatus] = field(default_factory=dict)
    busy: bool = False


@dataclass
class PipelineContext:
    settings: Settings
    sessions: sessionmaker[Session]
    store: ArtifactStore
    lease: LeaseHolder
    progress_interval_s: float

    def retry(self, call: Callable[[], T], what: str) -> T:
        """``call``, retried while the registry is unreachable (``settings.registry_retry_s``)."""
        return with_registry_retry(call, what, self.settings.registry_retry_s)

    @property
    def versions(self) -> VersionLoader:
        return VersionLoader(self.sessions, self.store, worker_cache_dir(self.settings))


def worker_cache_dir(settings: Settings) -> Path:
    """Where workers unpack checkpoints from the store (shared by every job of this machine)."""
    return settings.data_dir.expanduser() / "worker" / "cache"


def run_stage_job(
    stage_id: int,
    settings: Settings,
    *,
    store: ArtifactStore | None = None,
    progress_interval_s: float = 1.0,
) -> JobOutcome:
    """Bring stage ``stage_id``'s policy up to date: every queued stage, in order, or nothing if another
    worker holds the policy (it trains them)."""
    sessions = session_factory(settings.database_url)
    with sessions() as session:
        stage = stages.get(session, stage_id)
        if stage is None:
            raise LookupError(f"stage {stage_id} does not exist")
        policy_id, status = stage.policy_id, stage.status
    if status in FINAL:
        log.info("stage %s is already %s; nothing to do", stage_id, status)
        return JobOutcome(stage_id)
    lease = LeaseHolder(sessions, leases.policy_lease(policy_id), settings.stage_lease_s)
    context = PipelineContext(settings, sessions, store or make_store(settings), lease, progress_interval_s)
    finished: dict[int, StageStatus] = {}
    while True:
        if not lease.acquire():
            log.info(
                "policy %s is being trained by another worker; it trains stage %s too", policy_id, stage_id
            )
            return JobOutcome(stage_id, finished, busy=True)
        try:
            while (
                next_id := context.retry(lambda: _next_stage(sessions, policy_id), "next stage")
            ) is not None:
                finished[next_id] = _run_one(context, next_id)
        except LeaseLost as error:
            log.warning("%s; stopping", error)
            return JobOutcome(stage_id, finished)
        finally:
            _release(context)
        # A stage queued while the lease was held found it busy; look once more now it is free.
        if context.retry(lambda: _next_stage(sessions, policy_id), "next stage") is None:
            return JobOutcome(stage_id, finished)


def _release(context: PipelineContext) -> None:
    """Give the lease back; if the registry stays unreachable it simply lapses (``stage_lease_s``)."""
    try:
        context.retry(context.lease.release, "lease release")
    except Exception as error:  # noqa: BLE001 - an unreleased lease only delays the next job
        log.warning("%s: lease not released (%s); it lapses by itself", context.lease.name, error)


def _next_stage(sessions: sessionmaker[Session], policy_id: int) -> int | None:
    with sessions() as session:
        return stages.next_pending(session, policy_id)


def _claim(context: PipelineContext, stage_id: int) -> tuple[Stage, Policy, Dataset] | str:
    """Mark the stage running (one more attempt), or return why it cannot run."""
    with context.sessions() as session:
        stage = stages.get(session, stage_id)
        assert stage is not None
        policy = policies.get(session, stage.policy_id)
        assert policy is not None
        previous = stages.by_number(session, policy.id, stage.index - 1)
        if stage.index > 1 and (previous is None or previous.status != StageStatus.READY):
            state = "missing" if previous is None else previous.status
            return f"stage {stage.index - 1} is {state}; stages are learned strictly in order"
        if policy.current_version != stage.index - 1:
            return (
                f"policy is at version {policy.current_version}, stage {stage.index} needs {stage.index - 1}"
            )
        if stage.attempts >= context.settings.stage_max_attempts:
            return (
                f"the worker running this stage stopped {stage.attempts} times without finishing "
                f"(limit {context.settings.stage_max_attempts})"
            )
        if stage.status == StageStatus.RUNNING:
            log.warning(
                "stage %s: its worker was lost; running it again, from its checkpoint if any", stage.id
            )
        claimed = stages.claim(session, stage_id)
        session.commit()
        if not claimed:
            return ""
        session.refresh(stage)
        dataset = datasets.get(session, policy.id, stage.dataset_id)
        assert dataset is not None
        session.expunge_all()
        return stage, policy, dataset


def _fail(context: PipelineContext, stage_id: int, reason: str) -> StageStatus:
    def record() -> StageStatus:
        with context.sessions() as session:
            failed = stages.fail(session, stage_id, reason)
            session.commit()
            return StageStatus.FAILED if failed else stages.status_of(session, stage_id)

    status = context.retry(record, f"stage {stage_id} failure")
    log.error("stage %s failed: %s", stage_id, reason)
    return status


def _clean_dead_scratch(context: PipelineContext, stage_id: int) -> None:
    """Remove what an earlier attempt of the stage left in this machine's scratch area."""
    for leftover in context.settings.scratch_dir.glob(f"stage-{stage_id}-*"):
        shutil.rmtree(leftover, ignore_errors=True)


def _run_one(context: PipelineContext, stage_id: int) -> StageStatus:
    """Train and publish one stage; its final status."""
    claim = context.retry(lambda: _claim(context, stage_id), f"stage {stage_id} claim")
    if isinstance(claim, str):
        if claim:
            status = _fail(context, stage_id, claim)
            # discard reads the stage's checkpoint blobs from its row
            StoredCheckpoint(context.sessions, context.store, stage_id, None, 1.0).discard()
            return status
        with context.sessions() as session:
            return stages.status_of(session, stage_id)
    stage, policy, dataset = claim
    checkpoint = StoredCheckpoint(
        context.sessions, context.store, stage.id, stage.resume_artifact, context.settings.stage_checkpoint_s
    )
    if stage.attempts > 1:
        _clean_dead_scratch(context, stage.id)
        checkpoint.drop_stray(stage.stray_artifact)
    log.info("stage %s: training policy %s stage %s", stage.id, policy.name, stage.index)
    timings: dict[str, Any] = {"attempt": stage.attempts}
    scratch = Path(tempfile.mkdtemp(prefix=f"stage-{stage.id}-", dir=context.settings.scratch_dir))

    def report(session: Session, progress: Progress) -> bool:
        return stages.report_progress(session, stage.id, progress)

    monitor = JobMonitor(
        context.sessions, f"stage {stage.id}", report, context.lease, context.progress_interval_s
    )
    try:
        with monitor:
            began = time.perf_counter()
            device = resolve_device(context.settings.worker_device)
            model = context.versions.load(policy.id, stage.index - 1).to(device)
            timings["device"] = str(device)
            data = load_stage_dataset(
                context, dataset, FeatureSchema.from_dict(policy.feature_schema), scratch
            )
            config = stage.config
            timings["load"] = time.perf_counter() - began
            monitor.check()
            # New modules are initialised from torch's global generator: seed it per stage, so a stage
            # run again (or resumed) in any process gives the model an uninterrupted run would.
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(config.seed + stage.index)
                record = run_stage(model, data, config, progress=monitor.progress, checkpoint=checkpoint)
            if checkpoint.resumed_from is not None:
                timings["resumed_after_step"] = checkpoint.resumed_from
            monitor.set_phase("saving")
            began = time.perf_counter()
            artifact_key = put_directory(context.store, save_stage(model, stage.index, scratch / "stage"))
            timings["save"] = time.perf_counter() - began
            monitor.check()
        timings.update(record.timings)
        context.retry(
            lambda: _publish(context, stage, record, artifact_key, timings), f"stage {stage.id} publish"
        )
    except Cancelled:
        log.info("stage %s was cancelled; nothing published", stage.id)
        checkpoint.discard()
        return StageStatus.CANCELLED
    except LeaseLost:
        raise
    except SQLAlchemyError as error:
        if not registry_unreachable(error):
            status = _fail(context, stage.id, f"{type(error).__name__}: {error}")
            checkpoint.discard()
            return status
        # Retried for registry_retry_s and still unreachable: not the stage's fault. It stays running
        # with its checkpoint; its lease lapses and a live worker's sweep resumes it.
        log.error("stage %s: registry unreachable; left for the sweep to resume", stage.id)
        raise
    except Exception as error:
        status = _fail(context, stage.id, f"{type(error).__name__}: {error}")
        checkpoint.discard()
        return status
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    checkpoint.discard()
    log.info("stage %s ready: policy %s is at version %s", stage.id, policy.name, stage.index)
    return StageStatus.READY


def load_stage_dataset(
    context: PipelineContext, dataset: Dataset, schema: FeatureSchema, scratch: Path
) -> EpisodeDataset:
    """The stage's uploaded dataset, read back from the store and checked against the policy's schema."""
    path = scratch / ("dataset.hdf5" if dataset.format == "hdf5" else "dataset.archive")
    with context.store.open(dataset.artifact_key) as source, path.open("wb") as out:
        shutil.copyfileobj(source, out, 1 << 20)
    try:
        return load_dataset(path, schema=schema, workdir=scratch)
    finally:
        path.unlink(missing_ok=True)


def _publish(
    context: PipelineContext, stage: Stage, record: StageRecord, artifact_key: str, timings: dict[str, Any]
) -> None:
    """One transaction: the stage's modules, z-scores and record, and the policy's new version."""
    with context.sessions() as session:
        # The first statement writes, so SQLite takes its write lock here and the reads below are current.
        flipped = stages.publish(
            session,
            stage.id,
            record=record.to_dict(),
            timings=timings,
            artifact_key=artifact_key,
            loss=record.adapter_loss,
        )
        if not flipped:
            session.rollback()
            if stages.published(session, stage.id) == (StageStatus.READY, artifact_key):
                return  # a retry of a publish whose commit went through before the connection broke
            raise Cancelled(f"stage {stage.id} left 'running' before it was published")
        if leases.holder(session, context.lease.name).owner != context.lease.owner:
            session.rollback()
            raise LeaseLost(
                f"stage {stage.id}: the policy's lease passed to another worker before publishing"
            )
        if not policies.advance(session, stage.policy_id, stage.index):
            session.rollback()
            raise RuntimeError(f"policy {stage.policy_id} moved past version {stage.index - 1} meanwhile")
        record_stage_modules(session, stage, record)
        session.commit()
