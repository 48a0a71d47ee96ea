"""Dataset uploads: streamed to a temp area, validated completely against the policy's schema, then
stored and recorded in one step; anything that fails leaves no file and no row behind."""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from pathlib import Path

from fastapi import APIRouter, File, Response, UploadFile, status
from fastapi.responses import JSONResponse
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from clare.data import DatasetError, FeatureSchema
from service.api.deps import (
    Operator,
    PageDep,
    PathId,
    PolicyDep,
    Services,
    ServicesDep,
    SessionDep,
    Viewer,
    audit,
)
from service.api.idempotency import IdempotencyKey, once
from service.api.openapi import multipart_example
from service.api.uploads import Received, dataset_format, read_dataset, receive
from service.core.errors import ApiError
from service.core.security import Principal
from service.registry import datasets
from service.registry.models import Dataset, Policy
from service.schemas.common import READ_ERRORS, error_responses
from service.schemas.datasets import DatasetOut

router = APIRouter(prefix="/v1/policies/{policy}/datasets", tags=["datasets"])
log = logging.getLogger("clare.service.datasets")


def _out(dataset: Dataset, duplicate: bool) -> DatasetOut:
    return DatasetOut.model_validate(dataset).model_copy(update={"duplicate": duplicate})


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=DatasetOut,
    summary="Upload a demonstration dataset",
    description="Multipart field `file`: a LeRobot v3 dataset as .tar/.tar.gz/.zip (cameras as images or "
    "as AV1/H.264/HEVC video), or an HDF5 file in the LIBERO/robomimic layout. Only the features the "
    "policy uses are read, its state keys and cameras, and validated completely before the dataset is "
    "recorded; every other feature is listed in `ignored_features`. The same file uploaded again is "
    "answered (200) with the existing dataset.",
    responses={
        200: {"model": DatasetOut, "description": "Already uploaded"},
        **error_responses(
            401,
            403,
            404,
            409,
            413,
            415,
            422,
            invalid=("idempotency_key_reused", "schema_mismatch", "corrupt_file", "empty", "unsafe_archive"),
        ),
    },
    openapi_extra=multipart_example("a LeRobot v3 dataset as .tar.gz", file="hammer.tar.gz (binary)"),
)
def upload_dataset(
    principal: Operator,
    row: PolicyDep,
    response: Response,
    session: SessionDep,
    svc: ServicesDep,
    file: UploadFile = File(description="The dataset file."),
    idempotency_key: IdempotencyKey = None,
) -> DatasetOut | JSONResponse:
    policy = row.name
    filename = file.filename or "upload"
    kind = dataset_format(filename)
    scratch = Path(tempfile.mkdtemp(prefix="upload-", dir=svc.settings.scratch_dir))
    try:
        received = receive(file, scratch)
        return once(
            session,
            principal,
            idempotency_key,
            f"datasets:{policy}",
            (received.sha256, filename),
            lambda: _record_upload(row, filename, kind, received, scratch, response, session, svc, principal),
            DatasetOut,
            lambda: response.status_code or status.HTTP_201_CREATED,
        )
    except DatasetError as error:
        log.info("rejected upload %r for %s: %s (%s)", filename, policy, error.message, error.code)
        raise
    finally:
        file.file.close()
        shutil.rmtree(scratch, ignore_errors=True)


def _record_upload(
    row: Policy,
    filename: str,
    kind: str,
    received: Received,
    scratch: Path,
    response: Response,
    session: Session,
    svc: Services,
    principal: Principal,
) -> DatasetOut:
    """Validate the received file against the policy's schema, store it and record it (or find the
    same file recorded already: 200)."""
    path, sha256, size = received.path, received.sha256, received.size
    existing = datasets.by_content(session, row.id, sha256)
    if existing is not None:
        response.status_code = status.HTTP_200_OK
        return _out(existing, duplicate=True)
    started = time.perf_counter()
    dataset = read_dataset(path, FeatureSchema.from_dict(row.feature_schema), svc.settings, scratch)
    log.info(
        "read %r for %s in %.2f s (%d frames; ignored: %s)",
        filename,
        row.name,
        time.perf_counter() - started,
        dataset.num_frames,
        sorted(dataset.ignored) or "nothing",
    )
    key = svc.store.put_file(path)
    try:
        record = datasets.create(
            session,
            row.id,
            sha256=sha256,
            format=kind,
            filename=filename,
            tasks=dataset.tasks,
            num_episodes=dataset.num_episodes,
            num_frames=dataset.num_frames,
            size_bytes=size,
            fps=dataset.fps,
            artifact_key=key,
            ignored_features=dataset.ignored,
        )
        audit(session, principal, "dataset.upload", f"{row.name}/datasets/{record.id}", sha256=sha256)
        session.commit()
    except IntegrityError:
        session.rollback()
        existing = datasets.by_content(session, row.id, sha256)
        if existing is None:
            raise
        response.status_code = status.HTTP_200_OK
        return _out(existing, duplicate=True)
    except BaseException:
        session.rollback()
        _forget_blob(session, svc, key)
        raise
    return _out(record, duplicate=False)


def _forget_blob(session: Session, svc: Services, key: str) -> None:
    """Remove a just-stored blob that no recorded dataset uses (another policy may share it)."""
    if not datasets.blob_in_use(session, key):
        svc.store.delete(key)


@router.get("", response_model=list[DatasetOut], summary="List datasets", responses=READ_ERRORS)
def list_datasets(
    _: Viewer, row: PolicyDep, response: Response, pg: PageDep, session: SessionDep
) -> list[DatasetOut]:
    return pg.finish(
        [_out(d, duplicate=False) for d in datasets.listed(session, row.id, pg.window)], response
    )


@router.get("/{dataset_id}", response_model=DatasetOut, summary="Read one dataset", responses=READ_ERRORS)
def get_dataset(_: Viewer, row: PolicyDep, dataset_id: PathId, session: SessionDep) -> DatasetOut:
    dataset = datasets.get(session, row.id, dataset_id)
    if dataset is None:
        raise ApiError(404, "unknown_dataset", f"policy {row.name!r} has no dataset {dataset_id}")
    return _out(dataset, duplicate=False)
