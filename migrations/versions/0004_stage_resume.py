"""Stages remember their newest training checkpoint, so a restarted worker resumes instead of restarting.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-12
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("stages", sa.Column("resume_artifact", sa.String(length=64), nullable=True))


def downgrade() -> None:
    op.drop_column("stages", "resume_artifact")
