"""What the service answers, as plain dataclasses: one per response of the HTTP API, field for field
(tests/test_client_contract.py holds them against the server's schemas).

``decode`` builds one from a JSON answer: nested records, lists and maps of them, and times (ISO
8601, UTC). A field the server added since this client was released is ignored, so an older robot
keeps reading a newer server's answers.
"""

from __future__ import annotations

import dataclasses
import types
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, TypeVar, Union, get_args, get_origin, get_type_hints

T = TypeVar("T")


@dataclass(frozen=True)
class Policy:
    """A continually learning policy; ``current_version`` is its newest ready stage (0: the base)."""

    id: int
    name: str
    description: str
    feature_schema: dict[str, Any]
    policy_config: dict[str, Any]
    base_artifact: str
    current_version: int
    created_at: datetime


@dataclass(frozen=True)
class Dataset:
    """An uploaded demonstration dataset; ``duplicate`` when this exact file was uploaded before."""

    id: int
    filename: str
    format: str  # lerobot or hdf5
    tasks: list[str]
    num_episodes: int
    num_frames: int
    fps: int
    size_bytes: int
    sha256: str  # of the file: the same file uploaded again is this dataset
    artifact_key: str
    created_at: datetime
    ignored_features: dict[str, str] = field(default_factory=dict)
    duplicate: bool = False


@dataclass(frozen=True)
class Progress:
    """Where a stage or job is: ``step`` of ``total`` in ``phase``, the latest loss, seconds left."""

    phase: str | None
    step: int
    total: int
    loss: float | None
    eta_s: float | None


@dataclass(frozen=True)
class LayerRecord:
    """One expandable layer's part of a stage: the z-scores that decided, and what was added."""

    name: str
    z_scores: list[float]
    mean_errors: list[float]
    expanded: bool
    reason: str
    adapter: int
    discriminator: int
    links: list[int]
    adapter_parameters: int
    discriminator_parameters: int
    discriminator_loss: float | None
    error_mean: float | None
    error_std: float | None
    error_std_effective: float | None = None
    near_constant: bool = False
    prior_statistics: list[list[float]] = field(default_factory=list)


@dataclass(frozen=True)
class StageWarning:
    """Something about a stage an operator should look at: ``input_out_of_range`` (its state lies far
    outside the base's pre-training data) or ``error_spread`` (a layer's discriminator separates
    nothing)."""

    kind: str
    message: str
    layer: str | None
    dimension: int | None
    value: float | None


@dataclass(frozen=True)
class StageRecord:
    """What a ready stage saw, decided and added."""

    stage: int
    tasks: list[str]
    num_frames: int
    layers: list[LayerRecord]
    timings: dict[str, float] = field(default_factory=dict)
    adapter_loss: float | None = None
    z_score: str = "signed"
    adapters_added: int | None = None
    discriminators_added: int | None = None
    parameters_added: int | None = None
    warnings: list[StageWarning] = field(default_factory=list)


@dataclass(frozen=True)
class Stage:
    """Stage ``index`` of a policy (version ``index`` once it is ready); ``config`` is the CLARE
    configuration it trains with: the policy's, updated by ``hyperparameters``."""

    id: int
    index: int
    status: str
    progress: Progress
    dataset_id: int
    hyperparameters: dict[str, Any]
    config: dict[str, Any]
    record: StageRecord | None
    error: str | None
    timings: dict[str, Any]
    artifact_key: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


@dataclass(frozen=True)
class LayerSummary:
    """One expandable layer's part of a stage summary: its decision and its lowest z-scores as
    ``(j, z)``, z against the discriminator stage j added, lowest first; ``earlier`` discriminators
    existed before the stage."""

    name: str
    expanded: bool
    adapter: int
    reason: str
    earlier: int
    lowest: list[tuple[int, float]]


@dataclass(frozen=True)
class RecordSummary:
    """What a stage list shows of a ready stage's record; its size does not grow with the stage count."""

    tasks: list[str]
    adapters_added: int | None
    warnings: list[StageWarning]
    adapter_parameters: int
    discriminator_parameters: int
    layers: list[LayerSummary]


@dataclass(frozen=True)
class StageSummary:
    """A stage as ``list_stages`` reads it: everything ``Stage`` holds but the record, and the record's
    ``summary`` (None until the stage is ready). ``record`` is read only when asked for
    (``list_stages(policy, records=True)``); ``get_stage`` always reads it."""

    id: int
    index: int
    status: str
    progress: Progress
    dataset_id: int
    hyperparameters: dict[str, Any]
    config: dict[str, Any]
    summary: RecordSummary | None
    error: str | None
    timings: dict[str, Any]
    artifact_key: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    record: StageRecord | None = None


@dataclass(frozen=True)
class Adapter:
    id: int
    layer: str
    index: int
    stage: int
    num_params: int


@dataclass(frozen=True)
class Discriminator:
    id: int
    layer: str
    stage: int
    running_mean: float
    running_std: float
    effective_std: float | None
    adapter_id: int
    adapter_index: int
    auxiliary: bool


@dataclass(frozen=True)
class Evaluation:
    """r[n][m]: the success rate on task n (learned at stage n) after stage m."""

    task: str
    task_index: int
    stage_index: int
    success_rate: float
    rollouts: int
    created_at: datetime


@dataclass(frozen=True)
class EvaluatedTask:
    task_index: int
    task: str


@dataclass(frozen=True)
class EvaluationJob:
    """A queued evaluation, as POST .../evaluations answers it."""

    job_id: int
    status: str
    policy: str
    version: int
    rollouts: int
    max_steps: int
    tasks: list[EvaluatedTask]


@dataclass(frozen=True)
class EvaluationJobState:
    """Where an evaluation job is; ``success_rates`` (stage n -> r[n][version]) once done."""

    job_id: int
    policy: str
    version: int
    status: str
    progress: Progress
    error: str | None
    success_rates: dict[str, float] | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


@dataclass(frozen=True)
class PretrainingDataset:
    filename: str
    num_episodes: int
    num_frames: int
    tasks: list[str]
    ignored_features: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class PretrainingJob:
    """A pre-training job: a new base trained from ``datasets``; once ``status`` is done, ``policy``
    exists at version 0."""

    job_id: int
    policy: str
    status: str
    feature_schema: dict[str, Any]
    settings: dict[str, Any]
    datasets: list[PretrainingDataset]
    progress: Progress
    error: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


@dataclass(frozen=True)
class ApiKey:
    id: int
    prefix: str
    role: str
    name: str
    created_at: datetime
    revoked_at: datetime | None


@dataclass(frozen=True)
class CreatedKey(ApiKey):
    """A new key: ``key`` is its secret, in this answer only."""

    key: str = field(kw_only=True)


@dataclass(frozen=True)
class LayerRouting:
    """The routing decision at one expandable layer for one observation (Alg. 2)."""

    discriminator: int | None
    adapter: int | None
    errors: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class Timing:
    """Server-side milliseconds of one act call; requests arriving together share one batched call."""

    decode_ms: float
    inference_ms: float
    total_ms: float
    queue_ms: float = 0.0
    batch_size: int = 1


@dataclass(frozen=True)
class SocketMetadata:
    """The first frame of an act websocket: the policy, the version serving, its features and chunk."""

    policy: str
    model_version: int
    feature_schema: dict[str, Any]
    chunk_size: int
    n_action_steps: int


def decode(kind: type[T], data: Any) -> T:
    """``data`` (a decoded JSON object) as the dataclass ``kind``; unknown keys are ignored."""
    if not isinstance(data, dict):
        raise ValueError(f"{kind.__name__}: expected an object, got {type(data).__name__}")
    hints = get_type_hints(kind)
    values = {f.name: _value(hints[f.name], data[f.name]) for f in dataclasses.fields(kind) if f.name in data}
    return kind(**values)


def _value(kind: Any, value: Any) -> Any:
    origin, args = get_origin(kind), get_args(kind)
    if origin in (Union, types.UnionType):
        if value is None:
            return None
        (kind,) = (arg for arg in args if arg is not type(None))
        return _value(kind, value)
    if origin is list:
        return [_value(args[0], item) for item in value]
    if origin is tuple:
        return tuple(_value(arg, item) for arg, item in zip(args, value, strict=True))
    if origin is dict:
        return {key: _value(args[1], item) for key, item in value.items()}
    if dataclasses.is_dataclass(kind):
        return decode(kind, value)
    if kind is datetime:
        return datetime.fromisoformat(value)
    if kind is float:
        return float(value)
    return value
