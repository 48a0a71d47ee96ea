"""What the dashboard shows, read from the registry into plain dataclasses the templates render.

Every number on a page comes from here, so the tests can check the page against the registry."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from sqlalchemy.orm import Session

from clare_client.protocol import PENDING, JobStatus, StageStatus
from service.dashboard.continual_metrics import ContinualMetrics, continual_metrics
from service.jobs.pretraining import PretrainingPlan
from service.registry import audit, evaluations, jobs, modules, policies, stages
from service.registry.jobs import JobKind
from service.registry.models import Dataset, Job, Policy, Stage
from service.registry.paging import EVERYTHING, Window
from service.registry.transitions import Progress

STAGE_PAGE = 50  # stages per page of a policy's dashboard page
Z_COLUMNS = stages.SUMMARY_Z  # z-score columns of a stage's table; a later stage's lists the lowest
HEATMAP = 20  # tasks and stages of the success matrix drawn: the page's newest


def _fraction(step: int, total: int) -> float:
    return min(max(step / total, 0.0), 1.0) if total > 0 else 0.0


def as_utc(value: datetime | None) -> datetime | None:
    """SQLite hands back naive datetimes; every registry time is UTC."""
    if value is None:
        return None
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


@dataclass(frozen=True)
class WarningView:
    """One of a stage record's warnings (clare.continual.record.StageWarning)."""

    kind: str
    message: str


@dataclass(frozen=True)
class StageView:
    index: int
    status: str
    tasks: list[str]
    dataset_id: int
    dataset_name: str
    phase: str
    step: int
    total: int
    loss: float | None
    eta_s: float | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    adapters_added: int | None
    adapter_parameters: int | None
    discriminator_parameters: int | None
    error: str | None
    phases_s: dict[str, float] = field(default_factory=dict)  # seconds per phase of a finished stage
    warnings: list[WarningView] = field(default_factory=list)  # the record's stage_warnings

    @property
    def fraction(self) -> float:
        """How far the current phase is, 0..1 (1 once ready)."""
        if self.status == StageStatus.READY:
            return 1.0
        return _fraction(self.step, self.total)

    def duration_s(self, now: datetime) -> float | None:
        """Training time: finished - started, or so far while running."""
        if self.started_at is None:
            return None
        end = self.finished_at or (now if self.status == StageStatus.RUNNING else None)
        return None if end is None else max((end - self.started_at).total_seconds(), 0.0)

    def live(self, now: datetime) -> dict[str, Any]:
        """The JSON the page polls while a stage is pending."""
        return {
            "index": self.index,
            "status": self.status,
            "phase": self.phase,
            "step": self.step,
            "total": self.total,
            "fraction": self.fraction,
            "loss": self.loss,
            "eta_s": self.eta_s,
            "duration_s": self.duration_s(now),
            "error": self.error,
        }


@dataclass(frozen=True)
class LayerDecision:
    """One layer's part of a stage: the z-scores against earlier discriminators and what was added."""

    layer: str
    z_scores: list[float]  # against the discriminators of stages 1..n-1 (up to Z_COLUMNS of them)
    expanded: bool
    adapter: int
    reason: str
    # (stage j, z vs Dj) of the Z_COLUMNS lowest z-scores, lowest first: what a long stage's table
    # shows instead of one column per earlier discriminator
    lowest: list[tuple[int, float]] = field(default_factory=list)


@dataclass(frozen=True)
class StageDecisions:
    index: int
    gamma: float  # the stage's own (its configuration's)
    layers: list[LayerDecision]

    @property
    def compact(self) -> bool:
        """More earlier discriminators than columns: the table lists each layer's lowest z-scores."""
        return self.index - 1 > Z_COLUMNS


@dataclass(frozen=True)
class AdapterView:
    layer: str
    index: int
    stage: int
    num_params: int


@dataclass(frozen=True)
class LinkView:
    """Discriminator of (layer, stage) -> the adapter it routes to."""

    layer: str
    stage: int
    adapter: int
    auxiliary: bool
    running_mean: float
    running_std: float
    effective_std: float | None = None

    @property
    def discriminator(self) -> int:
        """Its index among the layer's discriminators, counted from 0 as the API's routing and stage
        records count them: stage n adds discriminator n - 1."""
        return self.stage - 1


@dataclass(frozen=True)
class SuccessMatrix:
    """r[n][m]: success on task n (learned at stage n) after stage m, both 1-based."""

    size: int
    tasks: dict[int, str]
    cells: dict[tuple[int, int], tuple[float, int]]  # (n, m) -> (success rate, rollouts)
    first: int = 1  # a window of a larger matrix starts here (rows and columns first..size)

    def window(self, first: int, last: int) -> SuccessMatrix:
        """Rows and columns first..last only, for drawing one page of a long life."""
        cells = {(n, m): v for (n, m), v in self.cells.items() if first <= n <= last and first <= m <= last}
        tasks = {n: t for n, t in self.tasks.items() if first <= n <= last}
        return SuccessMatrix(size=min(self.size, last), tasks=tasks, cells=cells, first=first)

    def complete_prefix(self) -> int:
        """The largest k whose k x k lower-triangular-by-stage part is fully evaluated."""
        k = 0
        while k < self.size and all((n, k + 1) in self.cells for n in range(1, k + 2)):
            k += 1
        return k

    def metrics(self) -> tuple[ContinualMetrics, int] | None:
        """AUC/FWT/NBT of the complete prefix, and its size; None before any complete evaluation."""
        k = self.complete_prefix()
        if k == 0:
            return None
        rows = [[self.cells[(n, m)][0] if m >= n else None for m in range(1, k + 1)] for n in range(1, k + 1)]
        return continual_metrics(rows), k


@dataclass(frozen=True)
class PolicySummary:
    name: str
    description: str
    version: int
    stages_total: int
    stages_ready: int
    active: StageView | None
    created_at: datetime
    metrics: tuple[ContinualMetrics, int] | None  # AUC/FWT/NBT of the fully evaluated stages, and how many


@dataclass(frozen=True)
class PretrainingView:
    """A pre-training job that has not finished: the base policy it will create, and how far it is."""

    job_id: int
    policy: str
    status: str
    phase: str
    step: int
    total: int
    loss: float | None
    eta_s: float | None
    preset: str
    datasets: list[str]
    created_at: datetime

    @property
    def fraction(self) -> float:
        return _fraction(self.step, self.total)


@dataclass(frozen=True)
class PolicyPage:
    name: str
    description: str
    version: int
    preset: str
    gamma: float | None
    feature_schema: dict[str, Any]
    created_at: datetime
    origin: str  # where its base (version 0) came from, in words
    stages: list[StageView]  # this page's
    matrix: SuccessMatrix  # the whole matrix (its metrics); ``heatmap`` the page's newest HEATMAP of it
    decisions: list[StageDecisions]
    adapters: list[AdapterView]  # those this page's stages added
    links: list[LinkView]  # the discriminators this page's stages added
    layers: list[str] = field(default_factory=list)  # expandable layers, shallow to deep
    page: int = 1
    pages: int = 1
    total_stages: int = 0
    ready_stages: int = 0
    total_adapters: int = 0
    pending: bool = False  # some stage of the policy (on any page) is queued or running
    heatmap: SuccessMatrix | None = None
    # (layer, adapter index) -> the discriminators (stage, auxiliary) that route to it, on any page
    routed_by: dict[tuple[str, int], list[tuple[int, bool]]] = field(default_factory=dict)

    @property
    def state_keys(self) -> list[tuple[str, int]]:
        """The observation.* keys the state is read from, in order, with their sizes."""
        keys = self.feature_schema.get("state_keys") or []
        if keys:
            return [(str(name), int(dim)) for name, dim in keys]
        return [("observation.state", int(self.feature_schema.get("state_dim") or 0))]


def _stage_view(stage: Stage, dataset: Dataset) -> StageView:
    progress = Progress.from_dict(stage.progress, stage.status)
    summary = stage.summary or {}
    sized = stage.summary is not None
    return StageView(
        index=stage.index,
        status=stage.status,
        tasks=list(summary.get("tasks") or dataset.tasks),
        dataset_id=stage.dataset_id,
        dataset_name=dataset.filename or f"dataset {dataset.id}",
        phase=progress.phase,
        step=progress.step,
        total=progress.total,
        loss=progress.loss,
        eta_s=progress.eta_s,
        created_at=as_utc(stage.created_at) or datetime.now(UTC),
        started_at=as_utc(stage.started_at),
        finished_at=as_utc(stage.finished_at),
        adapters_added=summary.get("adapters_added") if sized else None,
        adapter_parameters=summary.get("adapter_parameters") if sized else None,
        discriminator_parameters=summary.get("discriminator_parameters") if sized else None,
        error=stage.error,
        phases_s={
            name: float(value)
            for name, value in (stage.timings or {}).items()
            if name != "attempt" and isinstance(value, int | float)
        },
        warnings=[
            WarningView(kind=str(w.get("kind", "")), message=str(w.get("message", "")))
            for w in summary.get("warnings") or []
        ],
    )


def stage_views(session: Session, policy_id: int, window: Window = EVERYTHING) -> list[StageView]:
    rows = stages.with_datasets(session, policy_id, window=window, summaries=True)
    return [_stage_view(stage, dataset) for stage, dataset in rows]


def page_count(total: int) -> int:
    return max(1, math.ceil(total / STAGE_PAGE))


def stage_window(total: int, page: int | None) -> tuple[int, Window]:
    """The page (1-based; None or past the end: the newest stages) and the window of its stages."""
    pages = page_count(total)
    page = pages if page is None or page > pages else page
    return page, Window((page - 1) * STAGE_PAGE, STAGE_PAGE - 1)  # Window reads limit + 1 rows


def policy_summaries(session: Session) -> list[PolicySummary]:
    counts = stages.status_counts(session)
    active: dict[int, StageView] = {}
    for stage, dataset in stages.with_datasets(session, statuses=PENDING):
        if stage.policy_id not in active:  # the lowest pending index
            active[stage.policy_id] = _stage_view(stage, dataset)
    cells: dict[int, dict[tuple[int, int], tuple[float, int]]] = {}
    for row in evaluations.cells(session, None):
        cells.setdefault(row.policy_id, {})[(row.task_index, row.stage_index)] = (
            row.success_rate,
            row.rollouts,
        )
    summaries = []
    for policy in sorted(policies.listed(session), key=lambda policy: policy.name):
        per_status = {status: n for (pid, status), n in counts.items() if pid == policy.id}
        summaries.append(
            PolicySummary(
                name=policy.name,
                description=policy.description,
                version=policy.current_version,
                stages_total=sum(per_status.values()),
                stages_ready=per_status.get(StageStatus.READY, 0),
                active=active.get(policy.id),
                created_at=as_utc(policy.created_at) or datetime.now(UTC),
                metrics=_evaluated(cells.get(policy.id, {})).metrics(),
            )
        )
    return summaries


def pretraining_jobs(session: Session) -> list[PretrainingView]:
    """The pre-training jobs queued or running, oldest first (a finished one is a policy)."""
    return [_pretraining_view(job) for job in jobs.unfinished(session, JobKind.PRETRAINING)]


def _pretraining_view(job: Job) -> PretrainingView:
    plan = PretrainingPlan.from_dict(job.params["plan"])
    progress = Progress.from_dict(job.progress, job.status)
    return PretrainingView(
        job_id=job.id,
        policy=plan.name,
        status=job.status,
        phase=progress.phase,
        step=progress.step,
        total=progress.total,
        loss=progress.loss,
        eta_s=progress.eta_s,
        preset=plan.preset,
        datasets=[str(d.get("filename", "")) for d in job.params.get("datasets", [])],
        created_at=as_utc(job.created_at) or datetime.now(UTC),
    )


def policy_origin(session: Session, name: str) -> str:
    """Where the policy's base came from, from the audit entry that recorded its creation."""
    entry = audit.creation(session, name)
    if entry is None:
        return "not recorded"
    details = entry.details or {}
    origin = details.get("origin")
    if entry.action == "policy.import_export" or origin == "export":
        source = f" {details['filename']}" if details.get("filename") else ""
        return f"imported from the export archive{source} (at version {details.get('version', '?')})"
    if origin == "pretraining" or "pretraining" in details:
        job = jobs.get(session, int(details["pretraining"]), JobKind.PRETRAINING)
        if job is None or job.status != JobStatus.DONE:
            return f"pre-trained by job {details['pretraining']}"
        plan = PretrainingPlan.from_dict(job.params["plan"])
        files = ", ".join(str(d.get("filename", "")) for d in job.params.get("datasets", []))
        return f"pre-trained by job {job.id} ({plan.preset} preset, {plan.steps} steps) from {files}"
    if origin == "checkpoint":
        return f"imported from the checkpoint {details.get('filename', '')}".rstrip()
    if origin == "new":
        preset, seed = details.get("preset", ""), details.get("seed", 0)
        return f"a freshly initialised {preset} base (seed {seed}), not pre-trained"
    return "created or imported before origins were recorded"


def _evaluated(cells: dict[tuple[int, int], tuple[float, int]]) -> SuccessMatrix:
    size = max([0, *(max(n, m) for n, m in cells)])
    return SuccessMatrix(size=size, tasks={}, cells=cells)


def _matrix(session: Session, policy_id: int, views: list[StageView]) -> SuccessMatrix:
    rows = evaluations.cells(session, policy_id)
    tasks: dict[int, str] = {}
    for stage in views:
        if stage.status == StageStatus.READY:
            tasks[stage.index] = ", ".join(stage.tasks)
    cells: dict[tuple[int, int], tuple[float, int]] = {}
    for row in rows:
        tasks.setdefault(row.task_index, row.task)
        cells[(row.task_index, row.stage_index)] = (row.success_rate, row.rollouts)
    size = max([*tasks, *(m for _, m in cells), 0])
    return SuccessMatrix(size=size, tasks=tasks, cells=cells)


def _layer_decision(layer: dict[str, Any]) -> LayerDecision:
    lowest = [(int(j), float(z)) for j, z in layer.get("lowest", [])]
    every = int(layer.get("earlier", len(lowest))) <= len(lowest)  # all of them fit the table
    return LayerDecision(
        layer=layer["name"],
        z_scores=[z for _, z in sorted(lowest)] if every else [],
        expanded=bool(layer["expanded"]),
        adapter=int(layer["adapter"]),
        reason=str(layer.get("reason", "")),
        lowest=lowest,
    )


def policy_page(session: Session, policy: Policy, page: int | None = None) -> PolicyPage:
    """One page of the policy: at most STAGE_PAGE stages (by default the newest), what they decided
    and added; the counts, the metrics and the matrix of the whole policy. The queries it makes do
    not depend on how many stages the policy has."""
    counted = stages.counts(session, policy.id)
    total = sum(counted.values())
    page, window = stage_window(total, page)
    rows = stages.with_datasets(session, policy.id, window=window, summaries=True)
    views = [_stage_view(stage, dataset) for stage, dataset in rows]
    span = (views[0].index, views[-1].index) if views else (0, 0)
    decisions = [
        StageDecisions(
            index=stage.index,
            gamma=stage.config.gamma,
            layers=[_layer_decision(layer) for layer in stage.summary.get("layers", [])],
        )
        for stage, _ in rows
        if stage.status == StageStatus.READY and stage.summary is not None
    ]
    adapters = [
        AdapterView(layer=a.layer, index=a.index, stage=index, num_params=a.num_params)
        for a, index in modules.adapters(session, policy.id, stages=span)
    ]
    links = [
        LinkView(
            layer=d.layer,
            stage=stage_index,
            adapter=adapter_index,
            auxiliary=d.auxiliary,
            running_mean=d.running_mean,
            running_std=d.running_std,
            effective_std=d.effective_std,
        )
        for d, stage_index, adapter_index in modules.discriminators(session, policy.id, stages=span)
    ]
    links.sort(key=lambda link: (link.stage, link.layer))
    routed_by: dict[tuple[str, int], list[tuple[int, bool]]] = {}
    for d, stage_index, adapter_index in modules.discriminators(session, policy.id, adapters_of=span):
        routed_by.setdefault((d.layer, adapter_index), []).append((stage_index, d.auxiliary))
    # Layer order as the model has it (shallow to deep), from the first stage's record.
    layers: list[str] = []
    for decision in decisions:
        layers.extend(layer.layer for layer in decision.layers if layer.layer not in layers)
    for link in links:
        if link.layer not in layers:
            layers.append(link.layer)
    depth = {name: i for i, name in enumerate(layers)}
    adapters.sort(key=lambda a: (depth.get(a.layer, len(depth)), a.index))
    matrix = _matrix(session, policy.id, views)
    config = policy.policy_config or {}
    return PolicyPage(
        name=policy.name,
        description=policy.description,
        version=policy.current_version,
        feature_schema=dict(policy.feature_schema),
        preset=str((config.get("policy") or {}).get("preset_name", "")),
        gamma=float(g) if isinstance(g := (config.get("clare") or {}).get("gamma"), int | float) else None,
        created_at=as_utc(policy.created_at) or datetime.now(UTC),
        origin=policy_origin(session, policy.name),
        stages=views,
        matrix=matrix,
        decisions=decisions,
        adapters=adapters,
        links=links,
        layers=layers,
        page=page,
        pages=page_count(total),
        total_stages=total,
        ready_stages=counted.get(StageStatus.READY, 0),
        total_adapters=modules.adapter_count(session, policy.id),
        pending=any(counted.get(status, 0) for status in PENDING),
        heatmap=matrix.window(max(span[0], span[1] - HEATMAP + 1), span[1]) if views else matrix,
        routed_by=routed_by,
    )
