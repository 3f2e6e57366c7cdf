"""Who labeled a clip and how: ``label_source``, ``labeled_by``, ``labeled_at``.

Revision ID: 0007_suggestions
Revises: 0006_auto_retrain
Create Date: 2026-12-17 14:15:00 UTC

- ``clip.label_source``: how the last label change was made through the API: ``human`` (typed
  or corrected by a person: ``PATCH /v1/clips/{id}`` or a batch item that differs from the
  suggestion) or ``accepted_suggestion`` (a batch item equal to the clip's suggestion); null
  when not recorded (a label given at upload, or set before this revision);
- ``clip.labeled_by``: who made it (the ``X-Kinemetric-User`` header, else the API key's
  position ``api-key:<n>``), null when unknown;
- ``clip.labeled_at``: when.

Existing labeled rows get ``labeled_at = label_changed_at`` (when their label last changed); their
source and author stay null (unknown). Suggestions themselves are not stored: the API computes
them from the search index's snapshot (METHOD.md, "Label suggestions"). Columns are only added
and dropped in place (no table is rebuilt on SQLite).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007_suggestions"
down_revision: str | None = "0006_auto_retrain"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("clip", sa.Column("label_source", sa.String(length=32), nullable=True))
    op.add_column("clip", sa.Column("labeled_by", sa.String(length=255), nullable=True))
    op.add_column("clip", sa.Column("labeled_at", sa.DateTime(timezone=True), nullable=True))
    op.execute(sa.text("UPDATE clip SET labeled_at = label_changed_at WHERE label IS NOT NULL"))


def downgrade() -> None:
    op.drop_column("clip", "labeled_at")
    op.drop_column("clip", "labeled_by")
    op.drop_column("clip", "label_source")
