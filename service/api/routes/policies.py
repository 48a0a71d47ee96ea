"""Policies: create one with a freshly initialised base model, list them, read one."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import torch
from fastapi import APIRouter, Depends, status
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from clare.data import FeatureSchema
from service.api.deps import Services, audit, get_session, policy_by_name, require, services
from service.core.errors import ApiError
from service.core.security import Principal, Role
from service.registry.models import Policy
from service.schemas.common import error_responses
from service.schemas.policies import PolicyCreate, PolicyOut
from service.store import put_directory

router = APIRouter(prefix="/v1/policies", tags=["policies"])


def build_base_checkpoint(body: PolicyCreate, directory: Path) -> dict[str, object]:
    """Initialise the base policy from its preset (seeded, without touching the global RNG) and save it
    as a CLARE base checkpoint, the version-0 directory every later stage builds on."""
    from clare.continual import ClareConfig, ClarePolicy, save_base
    from clare.policy import FlowMatchingPolicy, PolicyConfig

    try:
        schema = FeatureSchema(
            state_dim=body.feature_schema.state_dim,
            action_dim=body.feature_schema.action_dim,
            cameras=dict(body.feature_schema.cameras),
        )
        config = PolicyConfig.preset(body.preset, schema, **body.overrides)
        clare_config = ClareConfig.preset(body.clare_preset, **body.clare_overrides)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(body.seed)
            model = ClarePolicy(FlowMatchingPolicy(config), clare_config)
    except (ValueError, TypeError) as error:  # the model's own checks name the bad setting
        raise ApiError(422, "invalid_policy_config", str(error)) from error
    save_base(model, directory)
    return {"policy": model.base.config.to_dict(), "clare": clare_config.to_dict()}


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=PolicyOut,
    summary="Create a policy with a new base model",
    responses=error_responses(401, 403, 409, 422),
)
def create_policy(
    body: PolicyCreate,
    session: Session = Depends(get_session),
    svc: Services = Depends(services),
    principal: Principal = Depends(require(Role.admin)),
) -> Policy:
    if session.scalars(select(Policy.id).where(Policy.name == body.name)).first() is not None:
        raise ApiError(409, "policy_exists", f"a policy named {body.name!r} already exists")
    scratch = Path(tempfile.mkdtemp(prefix="policy-", dir=svc.scratch_dir))
    try:
        config = build_base_checkpoint(body, scratch / "base")
        base_key = put_directory(svc.store, scratch / "base")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    policy = Policy(
        name=body.name,
        description=body.description,
        feature_schema=body.feature_schema.model_dump(mode="json"),
        policy_config=config,
        base_artifact=base_key,
        current_version=0,
    )
    session.add(policy)
    try:
        session.flush()
        audit(session, principal, "policy.create", body.name, preset=body.preset, base_artifact=base_key)
        session.commit()
    except IntegrityError as error:
        session.rollback()
        raise ApiError(409, "policy_exists", f"a policy named {body.name!r} already exists") from error
    return policy


@router.get("", response_model=list[PolicyOut], summary="List policies", responses=error_responses(401, 403))
def list_policies(
    session: Session = Depends(get_session), _: Principal = Depends(require(Role.viewer))
) -> list[Policy]:
    return list(session.scalars(select(Policy).order_by(Policy.id)))


@router.get(
    "/{policy}", response_model=PolicyOut, summary="Read one policy", responses=error_responses(401, 403, 404)
)
def get_policy(
    policy: str, session: Session = Depends(get_session), _: Principal = Depends(require(Role.viewer))
) -> Policy:
    return policy_by_name(session, policy)
