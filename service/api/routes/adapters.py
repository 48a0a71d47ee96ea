"""Adapters added by each stage (read-only: the worker writes them)."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.api.deps import PageDep, SessionDep, Viewer, policy_by_name
from service.registry import modules
from service.schemas.common import error_responses
from service.schemas.modules import AdapterOut

router = APIRouter(prefix="/v1/policies/{policy}/adapters", tags=["adapters"])


@router.get(
    "", response_model=list[AdapterOut], summary="List adapters", responses=error_responses(401, 403, 404)
)
def list_adapters(
    policy: str, response: Response, pg: PageDep, session: SessionDep, _: Viewer
) -> list[AdapterOut]:
    rows = modules.adapters(session, policy_by_name(session, policy).id, pg.window)
    out = [
        AdapterOut(id=a.id, layer=a.layer, index=a.index, stage=stage, num_params=a.num_params)
        for a, stage in rows
    ]
    return pg.finish(out, response)
