"""Registry tables. Every change here needs an Alembic revision in ``migrations/versions``.

Old stages, adapters and discriminators are immutable once their stage is ready; the uniqueness
constraints below make a second row for the same (policy, stage), (policy, layer, stage), ... impossible.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

from clare.continual.config import ClareConfig

# Named constraints keep Alembic migrations portable between SQLite and PostgreSQL.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


class StoredClareConfig(TypeDecorator[ClareConfig]):
    """A ClareConfig, stored as its JSON (``to_dict``) and read back as one (``from_dict``, so a field
    added since it was stored takes its default)."""

    impl = JSON
    cache_ok = True

    def process_bind_param(self, value: ClareConfig | None, dialect: Dialect) -> dict[str, Any] | None:
        return None if value is None else value.to_dict()

    def process_result_value(self, value: dict[str, Any] | None, dialect: Dialect) -> ClareConfig | None:
        return None if value is None else ClareConfig.from_dict(value)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class TimestampMixin:
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, nullable=False)


class Policy(TimestampMixin, Base):
    """One continually learning robot policy: a base checkpoint, its feature schema, its stages."""

    __tablename__ = "policies"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True, nullable=False)
    description: Mapped[str] = mapped_column(Text, default="", nullable=False)
    feature_schema: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict, nullable=False)
    policy_config: Mapped[dict[str, Any]] = mapped_column(
        JSON, default=dict, server_default=text("'{}'"), nullable=False
    )
    # Content address of the base checkpoint's directory manifest in the artifact store.
    base_artifact: Mapped[str] = mapped_column(String(64), default="", server_default="", nullable=False)
    # The newest ready stage (0 = only the base checkpoint); version n = base + stages 1..n.
    current_version: Mapped[int] = mapped_column(Integer, default=0, server_default="0", nullable=False)
    # How openpi clients' keys map onto the features (service.serving.openpi); null: the default mapping.
    openpi_mapping: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)

    stages: Mapped[list[Stage]] = relationship(back_populates="policy", order_by="Stage.index")


class Dataset(TimestampMixin, Base):
    """An uploaded demonstration set, recorded only after it validated against the policy's schema (so
    every recorded dataset can be learned)."""

    __tablename__ = "datasets"
    __table_args__ = (
        UniqueConstraint("policy_id", "sha256", name="uq_datasets_policy_sha256"),
        CheckConstraint("format IN ('lerobot', 'hdf5')", name="format"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"), nullable=False)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False)
    format: Mapped[str] = mapped_column(String(16), nullable=False)
    filename: Mapped[str] = mapped_column(String(256), default="", nullable=False)
    tasks: Mapped[list[str]] = mapped_column(JSON, default=list, nullable=False)
    num_episodes: Mapped[int] = mapped_column(Integer, nullable=False)
    num_frames: Mapped[int] = mapped_column(Integer, nullable=False)
    size_bytes: Mapped[int] = mapped_column(Integer, nullable=False)
    fps: Mapped[int] = mapped_column(Integer, nullable=False)
    artifact_key: Mapped[str] = mapped_column(String(64), nullable=False)
    ignored_features: Mapped[dict[str, str]] = mapped_column(
        JSON, default=dict, server_default=text("'{}'"), nullable=False
    )


class Stage(TimestampMixin, Base):
    """One continual-learning stage n of a policy; ``record`` is clare's StageRecord once it is ready.

    Its status changes only through service.registry.stages."""

    __tablename__ = "stages"
    __table_args__ = (
        UniqueConstraint("policy_id", "index", name="uq_stages_policy_index"),
        # The values of service.registry.stages.StageStatus, as migration 0002 wrote them.
        CheckConstraint(
            "status IN ('queued', 'running', 'ready', 'failed', 'cancelled')",
            name="status",
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"), nullable=False)
    index: Mapped[int] = mapped_column(Integer, nullable=False)
    status: Mapped[str] = mapped_column(String(16), default="queued", nullable=False)
    progress: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict, nullable=False)
    hyperparameters: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict, nullable=False)
    # The policy's CLARE configuration updated by ``hyperparameters``, checked when the stage was asked
    # for: what the stage trains with.
    config: Mapped[ClareConfig] = mapped_column(
        StoredClareConfig, nullable=False, server_default=text("'{}'")
    )
    dataset_id: Mapped[int] = mapped_column(ForeignKey("datasets.id"), nullable=False)
    record: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    # What the dashboard shows of ``record`` (service.registry.stages.summarize), without its arrays
    # over every earlier discriminator, which make a late stage's record hundreds of kilobytes.
    summary: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    timings: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict, nullable=False)
    # Manifest of this stage's new tensors in the artifact store, written before status flips to ready.
    artifact_key: Mapped[str | None] = mapped_column(String(64), nullable=True)
    # The newest training checkpoint (a blob in the store) a restarted worker resumes from; None once done.
    resume_artifact: Mapped[str | None] = mapped_column(String(64), nullable=True)
    # A checkpoint blob that may exist and is not the one to resume from: the one a save is about to
    # write, or the one it replaced and has yet to delete. The stage's next attempt or its discard
    # deletes it, so a worker killed inside a save strands no blob (worker.checkpoints).
    stray_artifact: Mapped[str | None] = mapped_column(String(64), nullable=True)
    # How many times a worker began training this stage; a stage whose workers keep dying fails.
    attempts: Mapped[int] = mapped_column(Integer, default=0, server_default="0", nullable=False)
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)

    policy: Mapped[Policy] = relationship(back_populates="stages")
    dataset: Mapped[Dataset] = relationship()


class Lease(Base):
    """Which worker may run a thing now (service.registry.leases): a policy's stage training
    (``policy:<id>``) or a job (``job:<id>``), held until ``expires_at`` (unix seconds) unless renewed,
    so a dead worker's claim lapses by itself."""

    __tablename__ = "leases"

    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    owner: Mapped[str | None] = mapped_column(String(128), nullable=True)
    expires_at: Mapped[float] = mapped_column(Float, default=0.0, server_default="0", nullable=False)


class WorkerHeartbeat(Base):
    """A running worker's last word (service.registry.workers): written every few seconds while it runs,
    with whether it reaches its broker, so /readyz can tell a dead or disconnected worker."""

    __tablename__ = "worker_heartbeats"

    name: Mapped[str] = mapped_column(String(200), primary_key=True)  # the Celery node name
    pid: Mapped[int] = mapped_column(Integer, nullable=False)
    queues: Mapped[list[str]] = mapped_column(JSON, default=list, nullable=False)
    connected: Mapped[bool] = mapped_column(Boolean, nullable=False)
    started_at: Mapped[float] = mapped_column(Float, nullable=False)
    seen_at: Mapped[float] = mapped_column(Float, nullable=False)


class Adapter(TimestampMixin, Base):
    """An adapter added to one expandable layer at one stage (Eq. 3)."""

    __tablename__ = "adapters"
    __table_args__ = (UniqueConstraint("policy_id", "layer", "index", name="uq_adapters_policy_layer_index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"), nullable=False)
    layer: Mapped[str] = mapped_column(String(256), nullable=False)
    index: Mapped[int] = mapped_column(Integer, nullable=False)
    stage_id: Mapped[int] = mapped_column(ForeignKey("stages.id", ondelete="CASCADE"), nullable=False)
    num_params: Mapped[int] = mapped_column(Integer, nullable=False)

    stage: Mapped[Stage] = relationship()


class Discriminator(TimestampMixin, Base):
    """The autoencoder of one (layer, stage), its error statistics and the adapter it routes to."""

    __tablename__ = "discriminators"
    __table_args__ = (
        UniqueConstraint("policy_id", "layer", "stage_id", name="uq_discriminators_policy_layer_stage"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"), nullable=False)
    layer: Mapped[str] = mapped_column(String(256), nullable=False)
    stage_id: Mapped[int] = mapped_column(ForeignKey("stages.id", ondelete="CASCADE"), nullable=False)
    running_mean: Mapped[float] = mapped_column(Float, nullable=False)
    running_std: Mapped[float] = mapped_column(Float, nullable=False)
    # what z-scores divide by: running_std floored at a share of running_mean; None before revision 0005
    effective_std: Mapped[float | None] = mapped_column(Float, nullable=True)
    adapter_id: Mapped[int] = mapped_column(ForeignKey("adapters.id"), nullable=False)
    auxiliary: Mapped[bool] = mapped_column(Boolean, nullable=False)

    stage: Mapped[Stage] = relationship()
    adapter: Mapped[Adapter] = relationship()


class StageZScore(Base):
    """The z-score (Eq. 6) of a stage's data under one existing discriminator, which decided expansion."""

    __tablename__ = "stage_zscores"
    __table_args__ = (
        UniqueConstraint("stage_id", "discriminator_id", name="uq_stage_zscores_stage_discriminator"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    stage_id: Mapped[int] = mapped_column(ForeignKey("stages.id", ondelete="CASCADE"), nullable=False)
    layer: Mapped[str] = mapped_column(String(256), nullable=False)
    discriminator_id: Mapped[int] = mapped_column(
        ForeignKey("discriminators.id", ondelete="CASCADE"), nullable=False
    )
    z: Mapped[float] = mapped_column(Float, nullable=False)
    mean_error: Mapped[float] = mapped_column(Float, nullable=False)


class Evaluation(TimestampMixin, Base):
    """r[n][m]: the success rate on task n (learned at stage n) after stage m."""

    __tablename__ = "evaluations"
    __table_args__ = (
        UniqueConstraint("policy_id", "task_index", "stage_index", name="uq_evaluations_policy_task_stage"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id", ondelete="CASCADE"), nullable=False)
    task: Mapped[str] = mapped_column(String(256), nullable=False)
    task_index: Mapped[int] = mapped_column(Integer, nullable=False)
    stage_index: Mapped[int] = mapped_column(Integer, nullable=False)
    success_rate: Mapped[float] = mapped_column(Float, nullable=False)
    rollouts: Mapped[int] = mapped_column(Integer, nullable=False)


class Job(TimestampMixin, Base):
    """A job that is not a stage, followed by its id: an evaluation of a policy version, or a
    pre-training run that makes a new policy. Its status changes only through service.registry.jobs;
    the worker running it holds its lease (service.registry.leases)."""

    __tablename__ = "jobs"
    __table_args__ = (
        CheckConstraint("kind IN ('evaluation', 'pretraining')", name="kind"),
        CheckConstraint("status IN ('queued', 'running', 'done', 'failed')", name="status"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(16), nullable=False)
    policy_id: Mapped[int | None] = mapped_column(
        ForeignKey("policies.id", ondelete="CASCADE"), nullable=True
    )
    status: Mapped[str] = mapped_column(String(16), default="queued", nullable=False)
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict, nullable=False)
    progress: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict, nullable=False)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class ApiKey(TimestampMixin, Base):
    """A bearer key; only its sha256 is stored, the prefix lets people tell keys apart."""

    __tablename__ = "api_keys"
    __table_args__ = (CheckConstraint("role IN ('robot', 'operator', 'admin', 'viewer')", name="role"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key_hash: Mapped[str] = mapped_column(String(64), unique=True, nullable=False)
    prefix: Mapped[str] = mapped_column(String(16), nullable=False)
    role: Mapped[str] = mapped_column(String(16), nullable=False)
    name: Mapped[str] = mapped_column(String(128), default="", nullable=False)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class DashboardSession(TimestampMixin, Base):
    """A dashboard sign-in: the sha256 of the cookie's random token, the key it was opened with and
    when it lapses. Revoking the key (or deleting it) ends its sessions."""

    __tablename__ = "dashboard_sessions"

    token_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    key_id: Mapped[int] = mapped_column(ForeignKey("api_keys.id", ondelete="CASCADE"), nullable=False)
    expires_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)


class AuditEntry(TimestampMixin, Base):
    """Who changed what: one row per state-changing request."""

    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    actor_key_id: Mapped[int | None] = mapped_column(ForeignKey("api_keys.id"), nullable=True)
    actor: Mapped[str] = mapped_column(String(128), nullable=False)
    action: Mapped[str] = mapped_column(String(64), nullable=False)
    target: Mapped[str] = mapped_column(String(256), nullable=False)
    details: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict, nullable=False)


class IdempotentRequest(TimestampMixin, Base):
    """The first answer to a creating POST sent with an ``Idempotency-Key``: a retry of the same
    request by the same caller gets this answer again instead of creating a second stage, job,
    dataset or policy (service.idempotency)."""

    __tablename__ = "idempotent_requests"
    __table_args__ = (
        UniqueConstraint("owner", "key", "scope", name="uq_idempotent_requests_owner_key_scope"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    owner: Mapped[str] = mapped_column(String(64), nullable=False)
    key: Mapped[str] = mapped_column(String(200), nullable=False)
    scope: Mapped[str] = mapped_column(String(300), nullable=False)
    fingerprint: Mapped[str] = mapped_column(String(64), nullable=False)
    status: Mapped[int] = mapped_column(Integer, nullable=False)
    body: Mapped[dict[str, Any]] = mapped_column(JSON, nullable=False)
