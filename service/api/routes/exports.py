"""Download any version of a policy as one archive (service.registry.exports), which POST /v1/policies/import
of this or another service reads back: the same weights, stages, records and datasets."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse
from starlette.background import BackgroundTask

from service.api.deps import Operator, PathId, PolicyDep, ServicesDep, SessionDep, audit
from service.core.errors import ApiError
from service.registry.exports import build_export, export_filename
from service.registry.versions import IncompleteVersion, VersionNotFound
from service.schemas.common import error_responses

router = APIRouter(prefix="/v1/policies/{policy}/versions", tags=["policies"])
ARCHIVE_TYPES = ("application/gzip", "application/octet-stream")


def _archive_type(accept: str | None) -> str:
    """application/gzip unless the client accepts only application/octet-stream among the two."""
    accepted = {part.split(";")[0].strip().lower() for part in (accept or "").split(",")}
    if "application/octet-stream" in accepted and "application/gzip" not in accepted:
        return "application/octet-stream"
    return "application/gzip"


@router.get(
    "/{version}/export",
    summary="Download a version as an export archive",
    description="A .tar.gz of version `version` (0 is the base): `export.json` (the version, the policy's "
    "description, each stage's record, hyperparameters, timings and dataset, and the sha256 of every "
    "file), `base/`, `stages/1..n/` and `datasets/`. `clare.continual.checkpoint.read_export` loads it "
    "bit-identically; `POST /v1/policies/import` of any service imports it. Served as application/gzip, "
    "or as application/octet-stream to a client that accepts only that (generated clients read binary "
    "bodies of that type).",
    response_class=FileResponse,
    responses={
        200: {
            "content": {kind: {"schema": {"type": "string", "format": "binary"}} for kind in ARCHIVE_TYPES}
        },
        **error_responses(401, 403, 404, 503),
    },
)
def export_version(
    request: Request,
    principal: Operator,
    row: PolicyDep,
    version: PathId,
    session: SessionDep,
    svc: ServicesDep,
) -> FileResponse:
    if version < 0:
        raise ApiError(404, "unknown_version", f"policy {row.name!r} has no version {version}")
    scratch = Path(tempfile.mkdtemp(prefix="export-", dir=svc.settings.scratch_dir))
    try:
        archive = build_export(session, svc.store, row, version, scratch)
    except VersionNotFound as error:
        shutil.rmtree(scratch, ignore_errors=True)
        raise ApiError(404, error.code, error.message) from error
    except IncompleteVersion as error:
        shutil.rmtree(scratch, ignore_errors=True)
        raise ApiError(503, "model_unavailable", str(error)) from error
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        raise
    audit(session, principal, "policy.export", row.name, version=version)
    session.commit()
    return FileResponse(
        archive,
        media_type=_archive_type(request.headers.get("accept")),
        filename=export_filename(row.name, version),
        background=BackgroundTask(shutil.rmtree, scratch, True),
    )
