"""What the auto-retrain policy compares: when labels changed, what each model's snapshot saw.

Revision ID: 0006_auto_retrain
Revises: 0005_model_report
Create Date: 2026-12-17 11:10:00 UTC

- ``clip.label_changed_at``: when the clip last entered, left or changed the labeled training set
  (relabeled, became ready with a label, deleted with one); indexed, since the policy counts the
  clips changed after a model's snapshot and reads the newest change.
- ``model.snapshot_at`` and ``model.snapshot_clips``: when the training read its clips and how
  many live ready clips there were then.

Existing rows: a labeled clip's ``label_changed_at`` is its ``updated_at`` (a rename after the
last model may then cost one extra automatic training, never a missed one); a model's
``snapshot_at`` is its ``created_at`` and ``snapshot_clips`` the clips it trained on. Columns are
only added and dropped in place (no table is rebuilt on SQLite).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006_auto_retrain"
down_revision: str | None = "0005_model_report"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("clip", sa.Column("label_changed_at", sa.DateTime(timezone=True), nullable=True))
    op.create_index("ix_clip_label_changed_at", "clip", ["label_changed_at"])
    op.add_column("model", sa.Column("snapshot_at", sa.DateTime(timezone=True), nullable=True))
    op.add_column("model", sa.Column("snapshot_clips", sa.Integer(), nullable=True))
    op.execute(sa.text("UPDATE clip SET label_changed_at = updated_at WHERE label IS NOT NULL"))
    op.execute(
        sa.text(
            "UPDATE model SET snapshot_at = created_at, snapshot_clips = n_labeled + n_unlabeled"
        )
    )


def downgrade() -> None:
    # Plain ALTER TABLE … DROP COLUMN (SQLite 3.35+), not a batch: rebuilding ``clip`` would
    # have to carry its partial unique index over by reflection.
    op.drop_column("model", "snapshot_clips")
    op.drop_column("model", "snapshot_at")
    op.drop_index("ix_clip_label_changed_at", table_name="clip")
    op.drop_column("clip", "label_changed_at")
