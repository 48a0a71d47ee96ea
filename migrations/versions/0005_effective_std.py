"""Discriminators record the effective standard deviation their z-scores divide by (std floored at a
share of the mean error); rows written before it have none.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("discriminators") as batch:
        batch.add_column(sa.Column("effective_std", sa.Float(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("discriminators") as batch:
        batch.drop_column("effective_std")
