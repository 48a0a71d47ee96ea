"""Stages: ask for one (202, queued, handed to the worker), follow its progress, read its record."""

from __future__ import annotations

import logging
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Response, status
from fastapi.responses import JSONResponse
from pydantic import TypeAdapter
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session

from clare.continual.config import ClareConfig
from clare_client.protocol import StageStatus
from service.api.deps import Operator, PageDep, PathId, PolicyDep, ServicesDep, SessionDep, Viewer, audit
from service.api.idempotency import IdempotencyKey, once
from service.core.errors import ApiError
from service.core.security import Principal
from service.jobs.queue import JobQueue
from service.registry import datasets, stages
from service.registry.models import Policy, Stage
from service.schemas.common import READ_ERRORS, error_responses
from service.schemas.stages import StageCreate, StageListed, StageOut, StageSummaryOut

router = APIRouter(prefix="/v1/policies/{policy}/stages", tags=["stages"])
_LISTED = TypeAdapter(list[StageListed])
_LISTED_WITH_RECORDS = TypeAdapter(list[StageSummaryOut])
log = logging.getLogger("clare.service.stages")


def _configuration(policy: Policy, hyperparameters: dict[str, Any]) -> ClareConfig:
    """The stage's configuration, checked now, not minutes later in the worker: unknown or invalid
    ClareConfig fields are a 422."""
    try:
        return stages.configuration(policy, hyperparameters)
    except (ValueError, TypeError) as error:
        raise ApiError(
            422, "invalid_hyperparameters", f"hyperparameters {hyperparameters}: {error}"
        ) from error


# Concurrent requests for one policy are numbered one after the other; each lost race costs one try.
NUMBERING_TRIES = 20


def _number_and_create(
    session: Session,
    principal: Principal,
    policy: str,
    policy_id: int,
    dataset_id: int,
    body: StageCreate,
    config: ClareConfig,
) -> Stage:
    """Release the numbers of failed or cancelled stages after the last live one and add the new stage
    after it (not committed)."""
    last, superseded = stages.release_numbers(session, policy_id)
    for old in superseded:  # the audit log keeps what the released numbers were
        audit(
            session,
            principal,
            "stage.supersede",
            f"{policy}/stages/{old.index}",
            status=old.status,
            error=old.error,
            dataset_id=old.dataset_id,
        )
    stage = stages.create(
        session,
        policy_id=policy_id,
        index=last + 1,
        dataset_id=dataset_id,
        hyperparameters=body.hyperparameters,
        config=config,
    )
    session.flush()
    return stage


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=StageOut,
    summary="Learn a dataset as the next stage",
    responses=error_responses(
        401, 403, 404, 409, 422, 503, invalid=("idempotency_key_reused", "invalid_hyperparameters")
    ),
)
def create_stage(
    principal: Operator,
    row: PolicyDep,
    body: StageCreate,
    session: SessionDep,
    svc: ServicesDep,
    idempotency_key: IdempotencyKey = None,
) -> Stage | JSONResponse:
    return once(
        session,
        principal,
        idempotency_key,
        f"stages:{row.name}",
        (body.model_dump(),),
        lambda: _create_stage(row, body, session, svc.queue, principal),
        StageOut,
        status.HTTP_202_ACCEPTED,
    )


def _create_stage(
    row: Policy, body: StageCreate, session: Session, queue: JobQueue, principal: Principal
) -> Stage:
    policy = row.name
    dataset = datasets.get(session, row.id, body.dataset_id)
    if dataset is None:
        raise ApiError(404, "unknown_dataset", f"policy {policy!r} has no dataset {body.dataset_id}")
    config = _configuration(row, body.hyperparameters)
    policy_id, dataset_id = row.id, dataset.id
    for attempt in range(NUMBERING_TRIES):
        try:
            stage = _number_and_create(session, principal, policy, policy_id, dataset_id, body, config)
            session.commit()  # the worker must find the row when the message arrives
            break
        except (IntegrityError, OperationalError) as error:
            # A concurrent request took the number first (or, on SQLite, held the write lock when this
            # transaction's snapshot was taken): number again, after it, in a new transaction.
            session.rollback()
            if attempt == NUMBERING_TRIES - 1:
                if isinstance(error, OperationalError):
                    raise
                raise ApiError(
                    409, "stage_conflict", "other stages kept taking the next number; retry"
                ) from error
    try:
        queue.send_stage(stage.id)
    except Exception as error:
        log.error("could not hand stage %s to the worker: %s", stage.id, error)
        stages.withdraw(session, stage)
        session.commit()
        raise ApiError(503, "queue_unavailable", f"the job queue is unreachable: {error}") from error
    audit(session, principal, "stage.create", f"{policy}/stages/{stage.index}", dataset_id=dataset_id)
    session.commit()
    return stage


LIST_DESCRIPTION = (
    "Each stage with its record's summary (tasks, sizes, warnings, per layer the decision and the lowest "
    "z-scores) instead of its record, whose arrays over every earlier discriminator make a late stage's "
    "record hundreds of kilobytes. `?include=record` adds the full records; "
    "`GET .../stages/{n}` reads one."
)


@router.get(
    "",
    response_model=list[StageSummaryOut],
    summary="List stages",
    description=LIST_DESCRIPTION,
    responses=READ_ERRORS,
)
def list_stages(
    _: Viewer,
    row: PolicyDep,
    response: Response,
    pg: PageDep,
    session: SessionDep,
    include: Annotated[
        Literal["record"] | None,
        Query(description="record: each stage's full record as well (many times the size of a page)."),
    ] = None,
) -> Response:
    records = include == "record"
    rows = pg.finish(stages.listed(session, row.id, pg.window, records=records), response)
    # Validated and written to JSON in one pass of pydantic's core: FastAPI's own path first builds
    # Python objects of every record's arrays, which dominates a page of late stages' records. Without
    # the records, StageListed never touches the deferred column.
    adapter = _LISTED_WITH_RECORDS if records else _LISTED
    body = adapter.dump_json(adapter.validate_python(rows, from_attributes=True))
    headers = {k: v for k, v in response.headers.items() if k.lower() != "content-length"}
    return Response(body, media_type="application/json", headers=headers)


def _stage(session: Session, row: Policy, n: int) -> Stage:
    stage = stages.by_number(session, row.id, n)
    if stage is None:
        raise ApiError(404, "unknown_stage", f"policy {row.name!r} has no stage {n}")
    return stage


@router.get("/{n}", response_model=StageOut, summary="Read stage n", responses=READ_ERRORS)
def get_stage(_: Viewer, row: PolicyDep, n: PathId, session: SessionDep) -> Stage:
    return _stage(session, row, n)


@router.post(
    "/{n}/cancel",
    response_model=StageOut,
    summary="Cancel stage n",
    description="A queued stage never starts; a running one stops at its next progress check and publishes "
    "nothing, so the previous version keeps serving. Cancelling a cancelled stage is a no-op.",
    responses=error_responses(401, 403, 404, 409),
)
def cancel_stage(principal: Operator, row: PolicyDep, n: PathId, session: SessionDep) -> Stage:
    policy, stage = row.name, _stage(session, row, n)
    # Conditional, so a worker publishing at this moment and this request cannot both win.
    if stages.cancel(session, stage.id, f"cancelled by {principal.name}"):
        audit(session, principal, "stage.cancel", f"{policy}/stages/{n}")
    session.commit()
    session.refresh(stage)
    if stage.status != StageStatus.CANCELLED:
        raise ApiError(409, "stage_finished", f"stage {n} of {policy!r} is already {stage.status}")
    return stage
