"""``model.report``: what a training run fitted and how it compared (issue 13, "Honest reports").

Revision ID: 0005_model_report
Revises: 0004_reindex
Create Date: 2026-12-17 11:05:00 UTC

One nullable JSON column written by the train job with the model's ``ready`` row: the
configuration actually fitted (a fallback such as supervised-only included), the per-class label
counts and the classes left out with the reason, the validation R-precision of the new model,
the active model's configuration and Euclidean on the same held-back queries with the standard
errors of the paired differences, the verdict of the activation rule and a fingerprint of the
training clips (API.md ``ModelReport``). Models trained before this revision keep NULL; adding a
nullable column needs no table rebuild, on SQLite either.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005_model_report"
down_revision: str | None = "0004_reindex"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("model") as batch:
        batch.add_column(sa.Column("report", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("model") as batch:
        batch.drop_column("report")
