"""Datasets lose ``status``: a dataset is recorded only once its upload validated, so the column only
ever held "ready". A downgrade writes that back.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-21
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("datasets") as batch:
        batch.drop_column("status")


def downgrade() -> None:
    with op.batch_alter_table("datasets") as batch:
        batch.add_column(sa.Column("status", sa.String(length=16), nullable=False, server_default="ready"))
