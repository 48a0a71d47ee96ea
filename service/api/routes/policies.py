"""Policies: create one with a freshly initialised base model or from an uploaded checkpoint, list
them, read one."""

from __future__ import annotations

import re
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, File, Form, Response, UploadFile, status
from fastapi.responses import JSONResponse
from sqlalchemy.orm import Session

from clare.continual.config import ClareConfig
from clare.data.archive import archive_kind, safe_extract
from clare.data.schema import FeatureSchema
from clare.policy.configuration import CONFIG_NAME, PolicyConfig
from service.api.deps import (
    Admin,
    Operator,
    PageDep,
    PolicyDep,
    Services,
    ServicesDep,
    SessionDep,
    Viewer,
    audit,
)
from service.api.idempotency import IdempotencyKey, once
from service.api.model_limits import check_served_config, check_uploaded_configs
from service.api.openapi import multipart_example
from service.api.uploads import Received, json_form_object, receive
from service.core.errors import ApiError
from service.core.security import Principal
from service.registry import policies
from service.registry.exports import ExportError, export_root, import_export
from service.registry.models import Policy
from service.registry.policies import PolicyExists
from service.schemas.common import READ_ERRORS, error_responses
from service.schemas.policies import NAME_PATTERN, OpenpiMappingIn, OpenpiMappingOut, PolicyCreate, PolicyOut
from service.serving import openpi
from service.store.manifest import put_directory

if TYPE_CHECKING:
    from clare.continual.policy import ClarePolicy

router = APIRouter(prefix="/v1/policies", tags=["policies"])


# What a configuration rejected by the model's constructors raises: its own checks (ValueError,
# TypeError), torch's (RuntimeError: negative sizes), arithmetic on huge numbers (OverflowError).
_CONFIG_ERRORS = (ValueError, TypeError, RuntimeError, OverflowError, IndexError, KeyError)


def _clare_config(preset: str, overrides: dict[str, Any]) -> ClareConfig:
    try:
        return ClareConfig.preset(preset, **overrides)
    except _CONFIG_ERRORS as error:
        raise ApiError(422, "invalid_policy_config", str(error)[:500]) from error


def _new_base(body: PolicyCreate) -> ClarePolicy:
    """The base the body describes; a setting the model rejects is a 422 that names it."""
    clare_config = _clare_config(body.clare_preset, body.clare_overrides)
    try:
        schema = FeatureSchema(
            state_dim=body.feature_schema.state_dim,
            action_dim=body.feature_schema.action_dim,
            cameras=dict(body.feature_schema.cameras),
            state_keys=tuple(body.feature_schema.state_keys),
        )
        config = PolicyConfig.preset(body.preset, schema, **body.overrides)
    except _CONFIG_ERRORS as error:  # the model's own checks name the bad setting
        raise ApiError(422, "invalid_policy_config", str(error)[:500]) from error
    check_served_config(config.to_dict())
    from clare.continual.checkpoint import new_base  # the model's code (torch), once a base is built

    try:
        return new_base(config, clare_config, seed=body.seed)
    except _CONFIG_ERRORS as error:
        raise ApiError(422, "invalid_policy_config", str(error)[:500]) from error


def _import_base(
    root: Path, directory: Path, clare_preset: str, clare_overrides: dict[str, Any]
) -> ClarePolicy:
    from clare.continual.checkpoint import import_base  # the model's code (torch), once a base is loaded

    try:
        return import_base(root, directory, lambda: _clare_config(clare_preset, clare_overrides))
    except ApiError:
        raise
    except Exception as error:  # noqa: BLE001 - any failure to load means the upload is not a checkpoint
        reason = str(error).replace(str(root), "archive").replace(str(directory), "checkpoint")
        raise ApiError(
            422, "invalid_checkpoint", f"the archive is not a loadable policy checkpoint: {reason}"
        ) from error


def _checkpoint_root(extracted: Path) -> Path:
    """The checkpoint may sit at the archive's top level or inside one top-level folder."""
    if (extracted / CONFIG_NAME).is_file():
        return extracted
    entries = [p for p in extracted.iterdir() if not p.name.startswith(".")]
    if len(entries) == 1 and entries[0].is_dir() and (entries[0] / CONFIG_NAME).is_file():
        return entries[0]
    raise ApiError(422, "invalid_checkpoint", f"the archive holds no {CONFIG_NAME} at its top level")


def _record(
    session: Session,
    svc: Services,
    principal: Principal,
    name: str,
    description: str,
    base_dir: Path,
    model: ClarePolicy,
    **origin: Any,
) -> Policy:
    """Store the checkpoint, then record the policy and its audit entry in one transaction; ``origin``
    (where the base came from) goes into the entry, which the dashboard shows."""
    base_key = put_directory(svc.store, base_dir)
    try:
        policy = policies.create(session, name, description, model, base_key)
    except PolicyExists as error:
        session.rollback()
        raise ApiError(409, "policy_exists", str(error)) from error
    audit(session, principal, "policy.create", name, base_artifact=base_key, **origin)
    session.commit()
    return policy


def _record_export(
    session: Session,
    svc: Services,
    principal: Principal,
    name: str,
    description: str | None,
    root: Path,
    filename: str,
) -> Policy:
    """An export archive's policy, stages, datasets and modules, recorded in one transaction."""
    try:
        policy = import_export(session, svc.store, root, name, description)
        audit(
            session,
            principal,
            "policy.import_export",
            name,
            version=policy.current_version,
            origin="export",
            filename=filename,
        )
        session.commit()
    except ExportError as error:
        session.rollback()
        raise ApiError(422, "invalid_checkpoint", str(error)) from error
    except PolicyExists as error:
        session.rollback()
        raise ApiError(409, "policy_exists", str(error)) from error
    except BaseException:
        session.rollback()
        raise
    return policy


def _check_new_name(session: Session, name: str) -> None:
    if not re.fullmatch(NAME_PATTERN, name):
        raise ApiError(422, "validation_error", f"name {name!r} must match {NAME_PATTERN}")
    if policies.by_name(session, name) is not None:
        raise ApiError(409, "policy_exists", f"a policy named {name!r} already exists")


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=PolicyOut,
    summary="Create a policy with a new base model",
    responses=error_responses(
        401, 403, 409, 422, invalid=("idempotency_key_reused", "invalid_policy_config")
    ),
)
def create_policy(body: PolicyCreate, session: SessionDep, svc: ServicesDep, principal: Admin) -> Policy:
    from clare.continual.checkpoint import save_base  # the model's code (torch), once a base is built

    _check_new_name(session, body.name)
    model = _new_base(body)
    scratch = Path(tempfile.mkdtemp(prefix="policy-", dir=svc.settings.scratch_dir))
    try:
        save_base(model, scratch / "base")
        return _record(
            session,
            svc,
            principal,
            body.name,
            body.description,
            scratch / "base",
            model,
            origin="new",
            preset=body.preset,
            seed=body.seed,
        )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


@router.post(
    "/import",
    status_code=status.HTTP_201_CREATED,
    response_model=PolicyOut,
    summary="Create a policy from an uploaded base checkpoint",
    description="Multipart: `file`, a .tar/.tar.gz/.zip of a checkpoint directory: either a CLARE base "
    "(`clare.json` beside the policy files), a plain policy (`config.json` + `model.safetensors`, as "
    "`clare pretrain` writes), which is wrapped with `clare_preset`/`clare_overrides`, or an export "
    "(`GET .../versions/{version}/export` of any service: the policy arrives at that version with its "
    "stages, their records and datasets; an empty `description` keeps the exported one). The feature "
    "schema comes from the checkpoint.",
    responses=error_responses(
        401,
        403,
        409,
        413,
        415,
        422,
        invalid=("idempotency_key_reused", "invalid_policy_config", "invalid_checkpoint", "unsafe_archive"),
    ),
    openapi_extra=multipart_example(
        "a checkpoint written by clare pretrain, wrapped with the small CLARE preset",
        name="arm-1",
        file="run-3000.tar.gz (binary)",
        description="bench arm, state only",
        clare_preset="small",
        clare_overrides='{"adapter_steps": 2000}',
    ),
)
def import_policy(
    session: SessionDep,
    svc: ServicesDep,
    principal: Admin,
    name: str = Form(description="URL-safe, unique."),
    file: UploadFile = File(description="The checkpoint archive."),
    description: str = Form("", max_length=2000),
    clare_preset: str = Form("small"),
    clare_overrides: str = Form("{}", description="JSON object of ClareConfig fields."),
    idempotency_key: IdempotencyKey = None,
) -> Policy | JSONResponse:
    overrides = json_form_object("clare_overrides", clare_overrides)
    filename = file.filename or "upload"
    if archive_kind(Path(filename.lower())) is None:
        raise ApiError(
            415, "unsupported_format", f"{filename!r}: upload the checkpoint as .tar, .tar.gz or .zip"
        )
    scratch = Path(tempfile.mkdtemp(prefix="import-", dir=svc.settings.scratch_dir))

    def record(received: Received) -> Policy:
        _check_new_name(session, name)
        extracted = safe_extract(received.path, scratch / "content")
        check_uploaded_configs(extracted)
        exported = export_root(extracted)
        if exported is not None:
            return _record_export(session, svc, principal, name, description or None, exported, filename)
        model = _import_base(_checkpoint_root(extracted), scratch / "base", clare_preset, overrides)
        return _record(
            session,
            svc,
            principal,
            name,
            description,
            scratch / "base",
            model,
            origin="checkpoint",
            filename=filename,
        )

    try:
        received = receive(file, scratch)
        return once(
            session,
            principal,
            idempotency_key,
            "import",
            (received.sha256, name, description, clare_preset, overrides),
            lambda: record(received),
            PolicyOut,
            status.HTTP_201_CREATED,
        )
    finally:
        file.file.close()
        shutil.rmtree(scratch, ignore_errors=True)


@router.get("", response_model=list[PolicyOut], summary="List policies", responses=error_responses(401, 403))
def list_policies(response: Response, pg: PageDep, session: SessionDep, _: Viewer) -> list[Policy]:
    return pg.finish(policies.listed(session, pg.window), response)


@router.get("/{policy}", response_model=PolicyOut, summary="Read one policy", responses=READ_ERRORS)
def get_policy(_: Viewer, row: PolicyDep) -> Policy:
    return row


def _mapping_out(row: Policy) -> OpenpiMappingOut:
    schema = FeatureSchema.from_dict(row.feature_schema)
    applied = openpi.mapping_for(schema, row.openpi_mapping)
    stored = None if row.openpi_mapping is None else OpenpiMappingIn.model_validate(row.openpi_mapping)
    return OpenpiMappingOut(features=applied.features, prompt=applied.prompt, stored=stored)


@router.get(
    "/{policy}/openpi/mapping",
    response_model=OpenpiMappingOut,
    summary="Read how openpi clients' keys map onto the policy's features",
    responses=READ_ERRORS,
)
def get_openpi_mapping(_: Viewer, row: PolicyDep) -> OpenpiMappingOut:
    return _mapping_out(row)


@router.put(
    "/{policy}/openpi/mapping",
    response_model=OpenpiMappingOut,
    summary="Set how openpi clients' keys map onto the policy's features",
    description="The entries are added to the default mapping (observation/<key> -> observation.<key>, "
    "cameras by name, prompt -> the instruction) or replace its entries; every target must be one of "
    "the policy's features. API processes apply it within CLARE_SERVING_REFRESH_S.",
    responses=error_responses(401, 403, 404, 422, invalid=("unknown_feature",)),
)
def put_openpi_mapping(
    body: OpenpiMappingIn, principal: Operator, row: PolicyDep, session: SessionDep
) -> OpenpiMappingOut:
    stored = body.model_dump()
    openpi.check_mapping(stored, FeatureSchema.from_dict(row.feature_schema))
    policies.set_openpi_mapping(session, row.id, stored)
    audit(session, principal, "policy.openpi_mapping", row.name, mapping=stored)
    session.commit()
    session.refresh(row)
    return _mapping_out(row)


@router.delete(
    "/{policy}/openpi/mapping",
    response_model=OpenpiMappingOut,
    summary="Go back to the default openpi mapping",
    responses=error_responses(401, 403, 404),
)
def delete_openpi_mapping(principal: Operator, row: PolicyDep, session: SessionDep) -> OpenpiMappingOut:
    policies.set_openpi_mapping(session, row.id, None)
    audit(session, principal, "policy.openpi_mapping", row.name, mapping=None)
    session.commit()
    session.refresh(row)
    return _mapping_out(row)
