"""Discriminators of each (layer, stage): running statistics and the adapter each routes to."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from clare_client.protocol import Role
from service.api.deps import get_session, policy_by_name, require
from service.api.pagination import Page, page
from service.core.security import Principal
from service.registry.models import Adapter, Discriminator, Stage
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
    policy: str,
    response: Response,
    pg: Page = Depends(page),
    session: Session = Depends(get_session),
    _: Principal = Depends(require(Role.viewer)),
) -> list[DiscriminatorOut]:
    row = policy_by_name(session, policy)
    rows = session.execute(
        pg.select(
            select(Discriminator, Stage.index, Adapter.index)
            .join(Stage, Discriminator.stage_id == Stage.id)
            .join(Adapter, Discriminator.adapter_id == Adapter.id)
            .where(Discriminator.policy_id == row.id)
            .order_by(Discriminator.layer, Stage.index)
        )
    )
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
