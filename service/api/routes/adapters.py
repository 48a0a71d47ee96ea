"""Adapters added by each stage (read-only: the worker writes them)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from clare_client.protocol import Role
from service.api.deps import get_session, policy_by_name, require
from service.api.pagination import Page, page
from service.core.security import Principal
from service.registry.models import Adapter, Stage
from service.schemas.common import error_responses
from service.schemas.modules import AdapterOut

router = APIRouter(prefix="/v1/policies/{policy}/adapters", tags=["adapters"])


@router.get(
    "", response_model=list[AdapterOut], summary="List adapters", responses=error_responses(401, 403, 404)
)
def list_adapters(
    policy: str,
    response: Response,
    pg: Page = Depends(page),
    session: Session = Depends(get_session),
    _: Principal = Depends(require(Role.viewer)),
) -> list[AdapterOut]:
    row = policy_by_name(session, policy)
    rows = session.execute(
        pg.select(
            select(Adapter, Stage.index)
            .join(Stage, Adapter.stage_id == Stage.id)
            .where(Adapter.policy_id == row.id)
            .order_by(Adapter.layer, Adapter.index)
        )
    )
    return pg.finish(
        [
            AdapterOut(id=a.id, layer=a.layer, index=a.index, stage=stage, num_params=a.num_params)
            for a, stage in rows
        ],
        response,
    )
