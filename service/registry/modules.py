"""The registry rows a ready stage adds: its adapters, its discriminators (statistics, linked adapter,
auxiliary flag) and the z-scores its data got from the discriminators before it. Written in the
transaction that publishes the stage (the worker) or imports it (an export archive)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from clare.continual import StageRecord
from service.registry.models import Adapter, Discriminator, Stage, StageZScore


def record_stage_modules(session: Session, stage: Stage, record: StageRecord) -> None:
    """Add the rows of ``record``, stage ``stage``'s; the earlier stages' rows must exist."""
    for layer in record.layers:
        if layer.expanded:
            session.add(
                Adapter(
                    policy_id=stage.policy_id,
                    layer=layer.name,
                    index=layer.adapter,
                    stage_id=stage.id,
                    num_params=layer.adapter_parameters,
                )
            )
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
                policy_id=stage.policy_id,
                layer=layer.name,
                stage_id=stage.id,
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
