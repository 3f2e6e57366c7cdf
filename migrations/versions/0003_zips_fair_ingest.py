"""Fair ingest: job.batch_id and job.batch_rank, and the index of the fair claim.

Revision ID: 0003_zips_fair_ingest
Revises: 0002_worker
Create Date: 2026-12-17 05:30:00 UTC

Every job carries the request (batch) that queued it and its rank in the round-robin order
across requests; the claim takes the lowest rank first (``service/core/db/repositories.py``). Jobs
queued before this revision get rank 0, so they are claimed first, in their old order.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003_zips_fair_ingest"
down_revision: str | None = "0002_worker"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("job") as batch:
        batch.add_column(sa.Column("batch_id", sa.String(length=32), nullable=True))
        batch.add_column(sa.Column("batch_rank", sa.Integer(), server_default="0", nullable=False))
    op.create_index("ix_job_fair_claim", "job", ["status", "batch_rank", "run_after", "id"])


def downgrade() -> None:
    op.drop_index("ix_job_fair_claim", table_name="job")
    with op.batch_alter_table("job") as batch:
        batch.drop_column("batch_rank")
        batch.drop_column("batch_id")
