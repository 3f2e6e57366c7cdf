"""Job status ``cancelled``, and the installation id that ties the database to its data folder.

Revision ID: 0002_worker
Revises: 0001
Create Date: 2026-12-17 05:20:00 UTC

Two small changes, both from issue 10:

- ``job.status`` may be ``cancelled`` (``POST /v1/jobs/{id}/cancel``): only the CHECK constraint
  changes. SQLite cannot alter a constraint, so the table is rebuilt in batch mode (the indexes,
  the partial unique index of pending trainings included, are recreated by Alembic). Dropping
  the old table fires ``model.job_id``'s ``ON DELETE SET NULL`` (foreign keys are on, and the
  pragma cannot change inside the migration's transaction), so those links are read first and
  written back after the rebuild.
- ``catalog_state.installation_id``: written at first start beside the file
  ``$KINEMETRIC_DATA_DIR/installation_id``; a start whose two ids differ is refused
  (``service/core/installation.py``). Nullable: an installation created before this revision gets
  its id at its next start.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002_worker"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_OLD_STATUSES = "status IN ('queued', 'running', 'done', 'failed')"
_NEW_STATUSES = "status IN ('queued', 'running', 'done', 'failed', 'cancelled')"


def _rebuild_job_status_check(statuses: str) -> None:
    bind = op.get_bind()
    links = bind.execute(sa.text("SELECT id, job_id FROM model WHERE job_id IS NOT NULL")).all()
    with op.batch_alter_table("job") as batch:
        batch.drop_constraint(op.f("ck_job_status"), type_="check")
        batch.create_check_constraint(op.f("ck_job_status"), statuses)
    for model_id, job_id in links:
        bind.execute(
            sa.text("UPDATE model SET job_id = :job WHERE id = :id"),
            {"job": job_id, "id": model_id},
        )


def upgrade() -> None:
    _rebuild_job_status_check(_NEW_STATUSES)
    with op.batch_alter_table("catalog_state") as batch:
        batch.add_column(sa.Column("installation_id", sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("catalog_state") as batch:
        batch.drop_column("installation_id")
    op.execute("UPDATE job SET status = 'failed' WHERE status = 'cancelled'")
    _rebuild_job_status_check(_OLD_STATUSES)
