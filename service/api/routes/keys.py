"""API keys: create (the secret is shown once), list, revoke."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response, status
from sqlalchemy import select
from sqlalchemy.orm import Session

from clare_client.protocol import Role
from service.api.deps import PathId, Services, audit, get_session, require, services
from service.api.pagination import Page, page
from service.core.errors import ApiError
from service.core.security import Principal, create_api_key, revoke_api_key
from service.registry.models import ApiKey
from service.schemas.common import error_responses
from service.schemas.keys import KeyCreate, KeyCreated, KeyOut

router = APIRouter(prefix="/v1/keys", tags=["keys"])


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=KeyCreated,
    summary="Create an API key",
    responses=error_responses(401, 403, 422),
)
def create_key(
    body: KeyCreate,
    session: Session = Depends(get_session),
    principal: Principal = Depends(require(Role.admin)),
) -> KeyCreated:
    row, plaintext = create_api_key(session, body.role, body.name)
    audit(session, principal, "key.create", f"keys/{row.id}", role=row.role, prefix=row.prefix)
    session.commit()
    return KeyCreated.model_validate({**KeyOut.model_validate(row).model_dump(), "key": plaintext})


@router.get("", response_model=list[KeyOut], summary="List API keys", responses=error_responses(401, 403))
def list_keys(
    response: Response,
    pg: Page = Depends(page),
    session: Session = Depends(get_session),
    _: Principal = Depends(require(Role.admin)),
) -> list[ApiKey]:
    return pg.finish(list(session.scalars(pg.select(select(ApiKey).order_by(ApiKey.id)))), response)


@router.delete(
    "/{key_id}", response_model=KeyOut, summary="Revoke an API key", responses=error_responses(401, 403, 404)
)
def revoke_key(
    key_id: PathId,
    session: Session = Depends(get_session),
    svc: Services = Depends(services),
    principal: Principal = Depends(require(Role.admin)),
) -> ApiKey:
    row = revoke_api_key(session, key_id)
    if row is None:
        raise ApiError(404, "unknown_key", f"no API key {key_id}")
    audit(session, principal, "key.revoke", f"keys/{key_id}")
    session.commit()
    svc.keys.clear()
    return row
