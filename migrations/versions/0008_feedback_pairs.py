"""``feedback_pair``: relevance judgements on search answers, as must-link / cannot-link pairs.

Revision ID: 0008_feedback
Revises: 0007_suggestions
Create Date: 2026-12-17 14:30:00 UTC

One row per unordered pair of clips, stored normalised (``clip_lo_id < clip_hi_id``, a CHECK and
a unique index): ``relevant`` (True must-link, False cannot-link), which of the two was the
query, the model version of the answer judged, who judged (``principal``) and when. Both clip
references cascade on a hard delete; the service removes a clip's pairs when it soft-deletes the
clip. A new table: nothing existing changes, so the downgrade only drops it.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008_feedback"
down_revision: str | None = "0007_suggestions"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "feedback_pair",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("public_id", sa.String(length=32), nullable=False),
        sa.Column("clip_lo_id", sa.Integer(), nullable=False),
        sa.Column("clip_hi_id", sa.Integer(), nullable=False),
        sa.Column("query_clip_id", sa.Integer(), nullable=False),
        sa.Column("relevant", sa.Boolean(), nullable=False),
        sa.Column("model_version", sa.Integer(), nullable=True),
        sa.Column("principal", sa.String(length=64), nullable=False),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.Column(
            "updated_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.CheckConstraint("clip_lo_id < clip_hi_id", name=op.f("ck_feedback_pair_ordered")),
        sa.CheckConstraint(
            "query_clip_id = clip_lo_id OR query_clip_id = clip_hi_id",
            name=op.f("ck_feedback_pair_query_in_pair"),
        ),
        sa.ForeignKeyConstraint(
            ["clip_lo_id"],
            ["clip.id"],
            name=op.f("fk_feedback_pair_clip_lo_id_clip"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["clip_hi_id"],
            ["clip.id"],
            name=op.f("fk_feedback_pair_clip_hi_id_clip"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_feedback_pair")),
        sa.UniqueConstraint("public_id", name=op.f("uq_feedback_pair_public_id")),
    )
    op.create_index("uq_feedback_pair", "feedback_pair", ["clip_lo_id", "clip_hi_id"], unique=True)
    op.create_index("ix_feedback_pair_hi", "feedback_pair", ["clip_hi_id"])


def downgrade() -> None:
    op.drop_index("ix_feedback_pair_hi", table_name="feedback_pair")
    op.drop_index("uq_feedback_pair", table_name="feedback_pair")
    op.drop_table("feedback_pair")
