"""Policies keep how openpi-style robot clients' keys map onto their features (``openpi_mapping``):
null, the default mapping (``observation/<key>`` to ``observation.<key>``, cameras by name,
``prompt`` to the task), until an operator sets one.

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-20
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0013"
down_revision = "0012"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("policies") as batch:
        batch.add_column(sa.Column("openpi_mapping", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("policies") as batch:
        batch.drop_column("openpi_mapping")
