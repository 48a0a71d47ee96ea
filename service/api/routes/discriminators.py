"""Discriminators of each (layer, stage): running statistics and the adapter each routes to."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.api.deps import PageDep, PolicyDep, SessionDep, Viewer
from service.registry import modules
from service.schemas.common import READ_ERRORS
from service.schemas.modules import DiscriminatorOut

router = APIRouter(prefix="/v1/policies/{policy}/discriminators", tags=["discriminators"])


@router.get("", response_model=list[DiscriminatorOut], summary="List discriminators", responses=READ_ERRORS)
def list_discriminators(
    _: Viewer, row: PolicyDep, response: Response, pg: PageDep, session: SessionDep
) -> list[DiscriminatorOut]:
    out = [
        DiscriminatorOut(
            id=d.id,
            layer=d.layer,
            stage=stage,
            running_mean=d.running_mean,
            running_std=d.running_std,
            effective_std=d.effective_std,
            adapter_id=d.adapter_id,
            adapter_index=adapter_index,
            auxiliary=d.auxiliary,
        )
        for d, stage, adapter_index in modules.discriminators(session, row.id, pg.window)
    ]
    return pg.finish(out, response)
