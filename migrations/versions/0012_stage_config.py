"""Stages keep the configuration they train with (``config``): the policy's CLARE configuration
updated by the stage's hyperparameters, checked once when the stage is asked for. Existing stages get
what the worker computed for them: the same update of their policy's configuration.

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-21
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0012"
down_revision = "0011"
branch_labels = None
depends_on = None

_policies = sa.table("policies", sa.column("id", sa.Integer()), sa.column("policy_config", sa.JSON()))
_stages = sa.table(
    "stages",
    sa.column("id", sa.Integer()),
    sa.column("policy_id", sa.Integer()),
    sa.column("hyperparameters", sa.JSON()),
    sa.column("config", sa.JSON()),
)


def upgrade() -> None:
    with op.batch_alter_table("stages") as batch:
        batch.add_column(sa.Column("config", sa.JSON(), nullable=False, server_default=sa.text("'{}'")))
    connection = op.get_bind()
    clare = {
        policy_id: (policy_config or {}).get("clare") or {}
        for policy_id, policy_config in connection.execute(sa.select(_policies.c.id, _policies.c.policy_config))
    }
    for stage_id, policy_id, hyperparameters in connection.execute(
        sa.select(_stages.c.id, _stages.c.policy_id, _stages.c.hyperparameters)
    ).all():
        config = {**clare.get(policy_id, {}), **(hyperparameters or {})}
        connection.execute(sa.update(_stages).where(_stages.c.id == stage_id).values(config=config))


def downgrade() -> None:
    with op.batch_alter_table("stages") as batch:
        batch.drop_column("config")
