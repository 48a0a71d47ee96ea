"""Adapters added by each stage (read-only: the worker writes them)."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.api.deps import PageDep, PolicyDep, SessionDep, Viewer
from service.registry import modules
from service.schemas.common import READ_ERRORS
from service.schemas.modules import AdapterOut

router = APIRouter(prefix="/v1/policies/{policy}/adapters", tags=["adapters"])


@router.get("", response_model=list[AdapterOut], summary="List adapters", responses=READ_ERRORS)
def list_adapters(
    _: Viewer, row: PolicyDep, response: Response, pg: PageDep, session: SessionDep
) -> list[AdapterOut]:
    out = [
        AdapterOut(id=a.id, layer=a.layer, index=a.index, stage=n, num_params=a.num_params)
        for a, n in modules.adapters(session, row.id, pg.window)
    ]
    return pg.finish(out, response)
