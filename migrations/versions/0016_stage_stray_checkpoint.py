"""Stages name the training-checkpoint blob a worker is about to write, or has yet to delete
(``stray_artifact``), so a worker killed inside a checkpoint save leaves no blob that nothing names:
the stage's next attempt, or its discard, deletes the stray.

Revision ID: 0016
Revises: 0015
Create Date: 2026-12-21
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0016"
down_revision = "0015"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("stages") as batch:
        batch.add_column(sa.Column("stray_artifact", sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("stages") as batch:
        batch.drop_column("stray_artifact")
