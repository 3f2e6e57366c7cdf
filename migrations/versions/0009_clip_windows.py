"""Time windows of each clip, for segment search inside long takes (issue 16).

Revision ID: 0009_windows
Revises: 0008_feedback
Create Date: 2026-12-17 14:10:00 UTC

- ``clip_window_set(clip_id, descriptor, windows, sha256, n_windows, n_features, size_bytes,
  created_at)``: one row per clip and descriptor, naming the blob (one ``.npy`` of float32,
  ``n_windows`` x ``n_features``) that holds the raw window vectors, and the library's window
  layout that made them; ``sha256`` NULL for a clip without a window.
- ``clip_window(clip_id, descriptor, position, start_s, end_s, scale_s)``: the windows' times,
  ``position`` being the row of the vector in the blob.

Existing clips get no windows here (computing them needs the files): segment search answers from
the clips that have them, and ``POST /v1/admin/reindex`` computes the others. Tables are only
created and dropped (no table is rebuilt on SQLite).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009_windows"
down_revision: str | None = "0008_feedback"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "clip_window_set",
        sa.Column("clip_id", sa.Integer(), nullable=False),
        sa.Column("descriptor", sa.String(length=64), nullable=False),
        sa.Column("windows", sa.String(length=64), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=True),
        sa.Column("n_windows", sa.Integer(), nullable=False),
        sa.Column("n_features", sa.Integer(), nullable=False),
        sa.Column("size_bytes", sa.Integer(), nullable=False),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.ForeignKeyConstraint(
            ["clip_id"],
            ["clip.id"],
            name=op.f("fk_clip_window_set_clip_id_clip"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("clip_id", "descriptor", name=op.f("pk_clip_window_set")),
    )
    op.create_index("ix_clip_window_set_descriptor", "clip_window_set", ["descriptor", "clip_id"])
    op.create_index(op.f("ix_clip_window_set_sha256"), "clip_window_set", ["sha256"])
    op.create_table(
        "clip_window",
        sa.Column("clip_id", sa.Integer(), nullable=False),
        sa.Column("descriptor", sa.String(length=64), nullable=False),
        sa.Column("position", sa.Integer(), nullable=False),
        sa.Column("start_s", sa.Float(), nullable=False),
        sa.Column("end_s", sa.Float(), nullable=False),
        sa.Column("scale_s", sa.Float(), nullable=False),
        sa.ForeignKeyConstraint(
            ["clip_id"], ["clip.id"], name=op.f("fk_clip_window_clip_id_clip"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("clip_id", "descriptor", "position", name=op.f("pk_clip_window")),
    )


def downgrade() -> None:
    op.drop_table("clip_window")
    op.drop_index(op.f("ix_clip_window_set_sha256"), table_name="clip_window_set")
    op.drop_index("ix_clip_window_set_descriptor", table_name="clip_window_set")
    op.drop_table("clip_window_set")
