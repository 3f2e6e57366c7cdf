"""Descriptor vectors per clip, the model's descriptor, the reindex job kind.

Revision ID: 0004_reindex
Revises: 0003_zips_fair_ingest
Create Date: 2026-12-17 05:20:00 UTC

- ``clip_vector(clip_id, descriptor, vector, n_features, created_at)``, one row per clip and
  descriptor key (``"vgpd@1"``, ``"motion@1"``…), so the vectors of two descriptors live side by
  side while a reindex runs. Every ``clip_features.vgpd`` is copied into a ``vgpd@1`` row (the
  vectors of revision 0001 are exactly VGPD), then the column is dropped: the sketch and the
  other per-clip fields stay in ``clip_features``.
- ``model.descriptor``: every existing model was trained on ``vgpd@1``.
- ``catalog_state.descriptor``: the descriptor of the Euclidean search while no model is active;
  ``vgpd@1`` when the database already holds clips (their only vectors), else left unset (the
  configured descriptor).
- the job kind ``reindex``, with at most one queued or running (a partial unique index, as for
  ``train``).

Batch operations, so SQLite rebuilds the tables it cannot alter in place (``migrations/env.py``
turns SQLite's foreign keys off around the migrations, so rebuilding ``job`` does not set
``model.job_id`` to NULL). The downgrade copies the ``vgpd@1`` vectors back into
``clip_features.vgpd``; a clip without one (none, as long as ingestion stores ``vgpd@1``, which
it always does) loses its features row and must be ingested again.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004_reindex"
down_revision: str | None = "0003_zips_fair_ingest"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

VGPD_KEY = "vgpd@1"
PENDING_TRAIN = "kind = 'train' AND status IN ('queued', 'running')"
PENDING_REINDEX = "kind = 'reindex' AND status IN ('queued', 'running')"
KINDS_BEFORE = "kind IN ('ingest', 'train')"
KINDS_AFTER = "kind IN ('ingest', 'train', 'reindex')"


def upgrade() -> None:
    op.create_table(
        "clip_vector",
        sa.Column("clip_id", sa.Integer(), nullable=False),
        sa.Column("descriptor", sa.String(length=64), nullable=False),
        sa.Column("vector", sa.LargeBinary(), nullable=False),
        sa.Column("n_features", sa.Integer(), nullable=False),
        sa.Column(
            "created_at", sa.DateTime(timezone=True), server_default=sa.func.now(), nullable=False
        ),
        sa.ForeignKeyConstraint(
            ["clip_id"], ["clip.id"], name=op.f("fk_clip_vector_clip_id_clip"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("clip_id", "descriptor", name=op.f("pk_clip_vector")),
    )
    op.create_index("ix_clip_vector_descriptor", "clip_vector", ["descriptor", "clip_id"])
    op.execute(
        sa.text(
            "INSERT INTO clip_vector (clip_id, descriptor, vector, n_features, created_at) "
            "SELECT clip_id, :key, vgpd, n_features, created_at FROM clip_features"
        ).bindparams(key=VGPD_KEY)
    )
    with op.batch_alter_table("clip_features") as batch:
        batch.drop_column("vgpd")

    with op.batch_alter_table("model") as batch:
        batch.add_column(
            sa.Column("descriptor", sa.String(length=64), nullable=False, server_default=VGPD_KEY)
        )
    with op.batch_alter_table("model") as batch:
        batch.alter_column("descriptor", server_default=None, existing_type=sa.String(64))

    with op.batch_alter_table("catalog_state") as batch:
        batch.add_column(sa.Column("descriptor", sa.String(length=64), nullable=True))
    op.execute(
        sa.text(
            "UPDATE catalog_state SET descriptor = :key WHERE EXISTS (SELECT 1 FROM clip_features)"
        ).bindparams(key=VGPD_KEY)
    )

    # The partial indexes are dropped and made again around the rebuild of ``job`` on SQLite
    # rather than trusting reflection to carry their WHERE clause over.
    op.drop_index("uq_job_one_pending_train", table_name="job")
    with op.batch_alter_table("job") as batch:
        batch.drop_constraint(op.f("ck_job_kind"), type_="check")
        batch.create_check_constraint(op.f("ck_job_kind"), sa.text(KINDS_AFTER))
    _pending_index("uq_job_one_pending_train", PENDING_TRAIN)
    _pending_index("uq_job_one_pending_reindex", PENDING_REINDEX)
    _check_foreign_keys()


def downgrade() -> None:
    op.execute(sa.text("DELETE FROM job WHERE kind = 'reindex'"))
    op.drop_index("uq_job_one_pending_reindex", table_name="job")
    op.drop_index("uq_job_one_pending_train", table_name="job")
    with op.batch_alter_table("job") as batch:
        batch.drop_constraint(op.f("ck_job_kind"), type_="check")
        batch.create_check_constraint(op.f("ck_job_kind"), sa.text(KINDS_BEFORE))
    _pending_index("uq_job_one_pending_train", PENDING_TRAIN)

    with op.batch_alter_table("catalog_state") as batch:
        batch.drop_column("descriptor")
    with op.batch_alter_table("model") as batch:
        batch.drop_column("descriptor")

    with op.batch_alter_table("clip_features") as batch:
        batch.add_column(sa.Column("vgpd", sa.LargeBinary(), nullable=True))
    op.execute(
        sa.text(
            "UPDATE clip_features SET vgpd = (SELECT v.vector FROM clip_vector v "
            "WHERE v.clip_id = clip_features.clip_id AND v.descriptor = :key)"
        ).bindparams(key=VGPD_KEY)
    )
    op.execute(sa.text("DELETE FROM clip_features WHERE vgpd IS NULL"))
    with op.batch_alter_table("clip_features") as batch:
        batch.alter_column("vgpd", nullable=False, existing_type=sa.LargeBinary())
    op.drop_index("ix_clip_vector_descriptor", table_name="clip_vector")
    op.drop_table("clip_vector")
    _check_foreign_keys()


def _pending_index(name: str, where: str) -> None:
    op.create_index(
        name,
        "job",
        ["kind"],
        unique=True,
        sqlite_where=sa.text(where),
        postgresql_where=sa.text(where),
    )


def _check_foreign_keys() -> None:
    """On SQLite (foreign keys off during the rebuilds), refuse to commit dangling references."""
    bind = op.get_bind()
    if bind.dialect.name != "sqlite":
        return
    dangling = bind.exec_driver_sql("PRAGMA foreign_key_check").all()
    if dangling:
        raise RuntimeError(f"migration would leave dangling foreign keys: {dangling[:5]}")
