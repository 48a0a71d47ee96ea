"""Discriminators of each (layer, stage): running statistics and the adapter each routes to."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.api.deps import PageDep, SessionDep, Viewer, policy_by_name
from service.registry import modules
from service.schemas.common import error_responses
from service.schemas.modules import DiscriminatorOut

router = APIRouter(prefix="/v1/policies/{policy}/discriminators", tags=["discriminators"])


@router.get(
    "",
    response_model=list[DiscriminatorOut],
    summary="List discriminators",
    responses=error_responses(401, 403, 404),
)
def list_discriminators(
    policy: str, response: Response, pg: PageDep, session: SessionDep, _: Viewer
) -> list[DiscriminatorOut]:
    rows = modules.discriminators(session, policy_by_name(session, policy).id, pg.window)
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
        for d, stage, adapter_index in rows
    ]
    return pg.finish(out, response)
