"""Job leases: a running job's worker renews a lease with heartbeats; a job whose lease ran
out is claimed again, and ``attempt`` fences the old worker out.

Running jobs claimed before this revision have no lease (NULL): the next claim takes them
over, as it does any job whose worker stopped renewing.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-17
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("attempt", sa.Integer(), server_default="0", nullable=False))
        batch.add_column(sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("lease_expires_at", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("progress", sa.Float(), nullable=True))
    # Workers claim by status and lease; running jobs are few, the index keeps the scan short.
    op.create_index("ix_runs_status_lease", "runs", ["status", "lease_expires_at"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_runs_status_lease", table_name="runs")
    with op.batch_alter_table("runs") as batch:
        for name in ("progress", "lease_expires_at", "heartbeat_at", "attempt"):
            batch.drop_column(name)
