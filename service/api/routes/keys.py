"""API keys: create (the secret is shown once), list, revoke."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from service.api.deps import Admin, PageDep, PathId, ServicesDep, SessionDep, audit
from service.core.errors import ApiError
from service.registry import keys
from service.registry.models import ApiKey
from service.schemas.common import READ_ERRORS, error_responses
from service.schemas.keys import KeyCreate, KeyCreated, KeyOut

router = APIRouter(prefix="/v1/keys", tags=["keys"])


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=KeyCreated,
    summary="Create an API key",
    responses=error_responses(401, 403, 422),
)
def create_key(body: KeyCreate, session: SessionDep, principal: Admin) -> KeyCreated:
    row, plaintext = keys.create_api_key(session, body.role, body.name)
    audit(session, principal, "key.create", f"keys/{row.id}", role=row.role, prefix=row.prefix)
    session.commit()
    return KeyCreated.model_validate({**KeyOut.model_validate(row).model_dump(), "key": plaintext})


@router.get("", response_model=list[KeyOut], summary="List API keys", responses=error_responses(401, 403))
def list_keys(response: Response, pg: PageDep, session: SessionDep, _: Admin) -> list[ApiKey]:
    return pg.finish(keys.listed(session, pg.window), response)


@router.delete("/{key_id}", response_model=KeyOut, summary="Revoke an API key", responses=READ_ERRORS)
def revoke_key(key_id: PathId, session: SessionDep, svc: ServicesDep, principal: Admin) -> ApiKey:
    row = keys.revoke(session, key_id)
    if row is None:
        raise ApiError(404, "unknown_key", f"no API key {key_id}")
    audit(session, principal, "key.revoke", f"keys/{key_id}")
    session.commit()
    svc.keys.clear()
    return row
