"""The registry rows a ready stage adds: its adapters, its discriminators (statistics, linked adapter,
auxiliary flag) and the z-scores its data got from the discriminators before it. Written in the
transaction that publishes the stage (the worker) or imports it (an export archive); read by the
API's lists and the dashboard."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from clare.continual import LayerRecord, StageRecord
from service.registry.models import Adapter, Discriminator, Stage, StageZScore
from service.registry.paging import EVERYTHING, Window


def record_stage_modules(session: Session, stage: Stage, record: StageRecord) -> None:
    """Add the rows of ``record``, stage ``stage``'s; the earlier stages' rows must exist."""

    def of_layer(layer: LayerRecord) -> dict[str, Any]:
        """What every row the stage adds at ``layer`` says of where it belongs."""
        return {"policy_id": stage.policy_id, "layer": layer.name, "stage_id": stage.id}

    for layer in record.layers:
        if layer.expanded:
            session.add(Adapter(**of_layer(layer), index=layer.adapter, num_params=layer.adapter_parameters))
    session.flush()
    adapters = {
        (row.layer, row.index): row.id
        for row in session.scalars(select(Adapter).where(Adapter.policy_id == stage.policy_id))
    }
    previous = {
        (row.layer, index): row.id
        for row, index in session.execute(
            select(Discriminator, Stage.index)
            .join(Stage, Discriminator.stage_id == Stage.id)
            .where(Discriminator.policy_id == stage.policy_id)
        )
    }
    for layer in record.layers:
        link = (layer.name, layer.adapter)
        if link not in adapters:
            raise RuntimeError(f"layer {layer.name!r} links to adapter {layer.adapter}, which has no row")
        session.add(
            Discriminator(
                **of_layer(layer),
                running_mean=layer.error_mean,
                running_std=layer.error_std,
                effective_std=layer.error_std_effective,
                adapter_id=adapters[link],
                auxiliary=not layer.expanded,
            )
        )
        for earlier, z, error in layer.evidence():
            discriminator = previous.get((layer.name, earlier))
            if discriminator is None:
                raise RuntimeError(
                    f"layer {layer.name!r}: no registry row for the discriminator of stage {earlier}"
                )
            session.add(
                StageZScore(
                    stage_id=stage.id, layer=layer.name, discriminator_id=discriminator, z=z, mean_error=error
                )
            )
    session.flush()


def adapters(
    session: Session, policy_id: int, window: Window = EVERYTHING, stages: tuple[int, int] | None = None
) -> list[tuple[Adapter, int]]:
    """The policy's adapters by layer and index, each with the number of the stage that added it;
    with ``stages`` (first, last) only those the stages numbered so added."""
    statement = (
        select(Adapter, Stage.index)
        .join(Stage, Adapter.stage_id == Stage.id)
        .where(Adapter.policy_id == policy_id)
        .order_by(Adapter.layer, Adapter.index)
    )
    if stages is not None:
        statement = statement.where(Stage.index.between(*stages))
    return [(adapter, stage) for adapter, stage in session.execute(window.apply(statement))]


def adapter_count(session: Session, policy_id: int) -> int:
    return int(session.scalar(select(func.count()).where(Adapter.policy_id == policy_id)) or 0)


def discriminators(
    session: Session,
    policy_id: int,
    window: Window = EVERYTHING,
    stages: tuple[int, int] | None = None,
    adapters_of: tuple[int, int] | None = None,
) -> list[tuple[Discriminator, int, int]]:
    """The policy's discriminators by layer and stage, each with its stage's number and the index (in
    the layer) of the adapter it routes to; with ``stages`` (first, last) only those the stages so
    numbered added, with ``adapters_of`` (first, last) only those routing to adapters they added."""
    statement = (
        select(Discriminator, Stage.index, Adapter.index)
        .join(Stage, Discriminator.stage_id == Stage.id)
        .join(Adapter, Discriminator.adapter_id == Adapter.id)
        .where(Discriminator.policy_id == policy_id)
        .order_by(Discriminator.layer, Stage.index)
    )
    if stages is not None:
        statement = statement.where(Stage.index.between(*stages))
    if adapters_of is not None:
        added_by = select(Stage.id).where(Stage.policy_id == policy_id, Stage.index.between(*adapters_of))
        statement = statement.where(Adapter.stage_id.in_(added_by))
    return [(row, stage, adapter) for row, stage, adapter in session.execute(window.apply(statement))]
