"""One lease for every kind of job: ``leases`` (a name, its holder and when it lapses) replaces the
per-policy ``policy_leases`` of stage training and the owner and lease columns of ``jobs``. A policy's
lease becomes ``policy:<id>``, a job's ``job:<id>``; both are carried over, and back on downgrade.

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-21
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None

_policy_leases = sa.table(
    "policy_leases",
    sa.column("policy_id", sa.Integer()),
    sa.column("owner", sa.String()),
    sa.column("expires_at", sa.Float()),
)
_jobs = sa.table(
    "jobs",
    sa.column("id", sa.Integer()),
    sa.column("owner", sa.String()),
    sa.column("lease_expires_at", sa.Float()),
)
_leases = sa.table(
    "leases", sa.column("name", sa.String()), sa.column("owner", sa.String()), sa.column("expires_at", sa.Float())
)


def upgrade() -> None:
    leases = op.create_table(
        "leases",
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("owner", sa.String(length=128), nullable=True),
        sa.Column("expires_at", sa.Float(), server_default="0", nullable=False),
        sa.PrimaryKeyConstraint("name", name=op.f("pk_leases")),
    )
    connection = op.get_bind()
    rows = [
        {"name": f"policy:{policy_id}", "owner": owner, "expires_at": expires_at}
        for policy_id, owner, expires_at in connection.execute(
            sa.select(_policy_leases.c.policy_id, _policy_leases.c.owner, _policy_leases.c.expires_at)
        )
    ]
    rows += [
        {"name": f"job:{job_id}", "owner": owner, "expires_at": expires_at}
        for job_id, owner, expires_at in connection.execute(
            sa.select(_jobs.c.id, _jobs.c.owner, _jobs.c.lease_expires_at).where(_jobs.c.owner.is_not(None))
        )
    ]
    if rows:
        op.bulk_insert(leases, rows)
    op.drop_table("policy_leases")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("owner")
        batch.drop_column("lease_expires_at")


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("owner", sa.String(length=128), nullable=True))
        batch.add_column(sa.Column("lease_expires_at", sa.Float(), server_default="0", nullable=False))
    policy_leases = op.create_table(
        "policy_leases",
        sa.Column("policy_id", sa.Integer(), autoincrement=False, nullable=False),
        sa.Column("owner", sa.String(length=128), nullable=True),
        sa.Column("stage_id", sa.Integer(), nullable=True),
        sa.Column("expires_at", sa.Float(), server_default="0", nullable=False),
        sa.ForeignKeyConstraint(
            ["policy_id"], ["policies.id"], name=op.f("fk_policy_leases_policy_id_policies"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["stage_id"], ["stages.id"], name=op.f("fk_policy_leases_stage_id_stages"), ondelete="SET NULL"
        ),
        sa.PrimaryKeyConstraint("policy_id", name=op.f("pk_policy_leases")),
    )
    connection = op.get_bind()
    held = list(connection.execute(sa.select(_leases.c.name, _leases.c.owner, _leases.c.expires_at)))
    policies = [
        {"policy_id": int(name.split(":")[1]), "owner": owner, "expires_at": expires_at}
        for name, owner, expires_at in held
        if name.startswith("policy:")
    ]
    if policies:
        op.bulk_insert(policy_leases, policies)
    for name, owner, expires_at in held:
        if name.startswith("job:"):
            connection.execute(
                sa.update(_jobs)
                .where(_jobs.c.id == int(name.split(":")[1]))
                .values(owner=owner, lease_expires_at=expires_at)
            )
    op.drop_table("leases")
