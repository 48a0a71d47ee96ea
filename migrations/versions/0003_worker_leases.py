"""Worker bookkeeping: per-policy training leases and the attempt count of each stage.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-12
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("stages", sa.Column("attempts", sa.Integer(), server_default="0", nullable=False))
    op.create_table(
        "policy_leases",
        sa.Column("policy_id", sa.Integer(), autoincrement=False, nullable=False),
        sa.Column("owner", sa.String(length=128), nullable=True),
        sa.Column("stage_id", sa.Integer(), nullable=True),
        sa.Column("expires_at", sa.Float(), server_default="0", nullable=False),
        sa.ForeignKeyConstraint(
            ["policy_id"],
            ["policies.id"],
            name=op.f("fk_policy_leases_policy_id_policies"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["stage_id"], ["stages.id"], name=op.f("fk_policy_leases_stage_id_stages"), ondelete="SET NULL"
        ),
        sa.PrimaryKeyConstraint("policy_id", name=op.f("pk_policy_leases")),
    )


def downgrade() -> None:
    op.drop_table("policy_leases")
    op.drop_column("stages", "attempts")
