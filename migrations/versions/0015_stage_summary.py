"""Stages keep a summary of their record (``summary``): tasks, sizes, warnings and per layer the decision and
the 12 lowest z-scores, which the dashboard reads instead of records whose arrays over every earlier
discriminator grow with the stage count. Existing records are summarised here, with this
revision's own copy of service.registry.stages.summarize.

Revision ID: 0015
Revises: 0014
Create Date: 2026-12-20
"""

from __future__ import annotations

from typing import Any

import sqlalchemy as sa
from alembic import op

revision = "0015"
down_revision = "0014"
branch_labels = None
depends_on = None

LOWEST = 12
_stages = sa.table(
    "stages", sa.column("id", sa.Integer), sa.column("record", sa.JSON), sa.column("summary", sa.JSON)
)


def _summarize(record: dict[str, Any]) -> dict[str, Any]:
    layers = record.get("layers", [])
    return {
        "tasks": list(record.get("tasks") or []),
        "adapters_added": record.get("adapters_added"),
        "warnings": [dict(warning) for warning in record.get("warnings") or []],
        "adapter_parameters": sum(int(layer.get("adapter_parameters", 0)) for layer in layers),
        "discriminator_parameters": sum(int(layer.get("discriminator_parameters", 0)) for layer in layers),
        "layers": [
            {
                "name": layer["name"],
                "expanded": bool(layer["expanded"]),
                "adapter": int(layer["adapter"]),
                "reason": str(layer.get("reason", "")),
                "earlier": len(layer.get("z_scores", [])),
                "lowest": sorted(
                    ([j, float(z)] for j, z in enumerate(layer.get("z_scores", []), start=1)),
                    key=lambda pair: pair[1],
                )[:LOWEST],
            }
            for layer in layers
        ],
    }


def upgrade() -> None:
    with op.batch_alter_table("stages") as batch:
        batch.add_column(sa.Column("summary", sa.JSON(), nullable=True))
    connection = op.get_bind()
    rows = connection.execute(sa.select(_stages.c.id, _stages.c.record).where(_stages.c.record.is_not(None)))
    for stage_id, record in rows.all():
        if isinstance(record, dict):
            connection.execute(
                sa.update(_stages).where(_stages.c.id == stage_id).values(summary=_summarize(record))
            )


def downgrade() -> None:
    with op.batch_alter_table("stages") as batch:
        batch.drop_column("summary")
