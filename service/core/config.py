"""Process configuration, read from ``CLARE_*`` environment variables (and an optional ``.env``)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"]
# The Host names of the machine itself: what the API answers unless told its public names.
LOCAL_HOSTS = "localhost,127.0.0.1,[::1]"


class Settings(BaseSettings):
    """Everything a service or worker process needs to find its database, broker and artifacts.

    The defaults form the embedded configuration: every piece of state lives in files under
    ``data_dir``, so one machine with no servers installed runs the whole system.
    """

    model_config = SettingsConfigDict(env_prefix="CLARE_", env_file=".env", extra="ignore")

    data_dir: Path = Field(default=Path(".clare"), description="Root of all embedded state.")
    database_url: str = Field(default="", description="SQLAlchemy URL of the registry database.")
    broker_url: str = Field(default="", description="Celery broker URL.")
    result_backend: str = Field(default="", description="Celery result backend URL.")
    artifact_root: Path | None = Field(default=None, description="Directory of the artifact store.")
    log_level: LogLevel = Field(default="INFO", description="Log level of every CLARE logger.")
    artifact_backend: Literal["local", "s3"] = Field(default="local", description="Artifact store kind.")
    s3_bucket: str = Field(default="", description="Bucket of the S3 artifact store.")
    s3_prefix: str = Field(default="", description="Key prefix inside the S3 bucket.")
    s3_endpoint_url: str = Field(default="", description="S3-compatible endpoint; empty means AWS.")
    s3_region: str = Field(default="us-east-1", description="Region of the S3 artifact store.")
    max_request_bytes: int = Field(default=16 << 20, gt=0, description="Body limit except uploads.")
    max_upload_bytes: int = Field(
        default=1 << 30,
        gt=0,
        description="Body limit of dataset, checkpoint and pre-training uploads; larger only by choice.",
    )
    http_max_header_bytes: int = Field(
        default=64 << 10, ge=1024, description="Most bytes of a request line and headers (beyond: 400)."
    )
    http_header_timeout_s: float = Field(
        default=20.0,
        gt=0,
        description="Time a connection has to send complete request headers, from opening or from "
        "the previous response (beyond: 408 and closed).",
    )
    http_body_timeout_s: float = Field(
        default=30.0,
        gt=0,
        description="Time a request body may take, plus one second per `http_body_min_rate` bytes "
        "received (beyond: the connection is closed).",
    )
    http_body_min_rate: int = Field(
        default=8192, ge=0, description="Bytes per second that extend a request body's time by one second."
    )
    http_keep_alive_s: float = Field(
        default=5.0, gt=0, description="How long an idle keep-alive connection stays open."
    )
    http_max_connections: int = Field(
        default=1000,
        ge=1,
        description="Most open connections per API process (lowered to stay 64 below the open-file "
        "limit); beyond it a new connection gets 503 and is closed.",
    )
    upload_read_timeout_s: float = Field(
        default=900.0, gt=0, description="How long reading and validating one uploaded dataset may take."
    )
    dev_no_auth: bool = Field(default=False, description="Serve without API keys (development only).")
    trusted_hosts: str = Field(
        default=LOCAL_HOSTS,
        description="Comma-separated Host header values the API answers (`*.example.com` matches "
        "subdomains, `*` any); the default, local names only, suits a proxy on the same machine or "
        "none; with `dev_no_auth` and nothing set, `*`. Others get 400 untrusted_host.",
    )
    stage_lease_s: float = Field(
        default=30.0, gt=0, description="How long a worker's claim on a policy lasts unless it renews it."
    )
    stage_checkpoint_s: float = Field(
        default=60.0, gt=0, description="How often a training stage saves a checkpoint to resume from."
    )
    worker_device: str = Field(
        default="auto",
        pattern=r"^(auto|cpu|cuda(:\d+)?)$",
        description="Where a worker trains and evaluates: auto (a GPU when there is one), cpu, cuda[:N].",
    )
    stage_max_attempts: int = Field(
        default=3, ge=1, description="Times a stage is started before a stage whose workers keep dying fails."
    )
    stage_sweep_s: float = Field(
        default=15.0, gt=0, description="How often each idle worker looks for work that lost its worker."
    )
    worker_heartbeat_s: float = Field(
        default=5.0,
        gt=0,
        description="How often each worker records its heartbeat; three missed ones make it dead in /readyz.",
    )
    registry_retry_s: float = Field(
        default=120.0, ge=0, description="How long a worker retries a registry write through an outage."
    )
    serving_refresh_s: float = Field(
        default=1.0,
        ge=0,
        description="How often each API process reads the policies' current versions from the registry "
        "and loads a newly published one before swapping it in (act re-reads them as often).",
    )
    serving_preload: int = Field(
        default=16,
        ge=0,
        description="Most policies an API process loads and keeps current before any act asks for them "
        "(it warms them at start); others load on their first act and are kept current from then on.",
    )
    serving_threads: int = Field(
        default=0,
        ge=0,
        description="torch CPU threads of each API process (`clare serve --threads`); 0: torch's own choice.",
    )
    act_batch_window_ms: float = Field(
        default=5.0,
        ge=0,
        le=1000,
        description="How long the first act request of a batch may wait for others to share its model call.",
    )
    act_max_batch: int = Field(
        default=32, ge=1, le=1024, description="Most act requests one batched model call answers (1: none)."
    )

    @model_validator(mode="after")
    def _fill_embedded_defaults(self) -> Settings:
        data_dir = self.data_dir.expanduser()
        if not self.database_url:
            self.database_url = f"sqlite:///{data_dir / 'registry.db'}"
        if not self.broker_url:
            self.broker_url = f"sqla+sqlite:///{data_dir / 'broker.db'}"
        if not self.result_backend:
            self.result_backend = f"db+sqlite:///{data_dir / 'results.db'}"
        if self.artifact_root is None:
            self.artifact_root = data_dir / "artifacts"
        return self

    @property
    def trusted_host_list(self) -> list[str]:
        """``trusted_hosts`` as a list of patterns, lower case; ``*`` in development unless set."""
        if self.dev_no_auth and "trusted_hosts" not in self.model_fields_set:
            return ["*"]  # development answers any name it is reached by
        return [host.strip().lower() for host in self.trusted_hosts.split(",") if host.strip()]

    @property
    def is_embedded(self) -> bool:
        """True when the broker is the SQLite transport, so the API process should start a worker."""
        return self.broker_url.startswith("sqla+sqlite")

    @property
    def scratch_dir(self) -> Path:
        """Temporary area for uploads, checkpoints being built and stages being trained, shared by the
        API and the worker; whoever makes an entry removes it."""
        path = self.data_dir.expanduser() / "tmp"
        path.mkdir(parents=True, exist_ok=True)
        return path

    def ensure_dirs(self) -> None:
        """Create the directories the embedded defaults point into."""
        self.data_dir.expanduser().mkdir(parents=True, exist_ok=True)
        assert self.artifact_root is not None
        self.artifact_root.mkdir(parents=True, exist_ok=True)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, read once; tests call ``get_settings.cache_clear()`` to re-read."""
    return Settings()
