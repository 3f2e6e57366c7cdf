from __future__ import annotations

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext

from service.core.db import migrate
from service.core.db.base import Base
from service.core.db.engine import make_engine

TABLES = {
    "catalog_state",
    "clip",
    "clip_features",
    "clip_vector",
    "clip_window",
    "clip_window_set",
    "feedback_pair",
    "job",
    "model",
}


def _tables(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        return set(sa.inspect(engine).get_table_names()) - {"alembic_version"}
    finally:
        engine.dispose()


def test_upgrade_from_empty_then_downgrade_to_base(database_url):
    assert migrate.current_revision(database_url) is None
    assert not migrate.is_up_to_date(database_url)

    migrate.upgrade(database_url)
    assert migrate.current_revision(database_url) == migrate.head_revision()
    assert migrate.is_up_to_date(database_url)
    assert _tables(database_url) == TABLES

    migrate.downgrade(database_url, "base")
    assert migrate.current_revision(database_url) is None
    assert _tables(database_url) == set()

    migrate.upgrade(database_url)  # and up again: the downgrade left nothing behind
    assert _tables(database_url) == TABLES


def test_models_match_the_migration(database_url):
    migrate.upgrade(database_url)
    engine = make_engine(database_url)
    try:
        with engine.connect() as conn:
            context = MigrationContext.configure(conn, opts={"compare_type": True})
            diff = compare_metadata(context, Base.metadata)
    finally:
        engine.dispose()
    assert diff == []


def test_migration_seeds_the_catalog_row(database_url):
    migrate.upgrade(database_url)
    engine = make_engine(database_url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(sa.text("SELECT id, version FROM catalog_state")).all()
    finally:
        engine.dispose()
    assert [tuple(r) for r in rows] == [(1, 0)]


def test_sqlite_connections_use_wal_and_foreign_keys(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'k.db'}")
    try:
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 30000
    finally:
        engine.dispose()


def test_0002_allows_cancelled_and_keeps_the_model_job_links(database_url):
    migrate.upgrade(database_url, "0001")
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                sa.text(
                    "INSERT INTO job (id, public_id, kind, payload, status) "
                    "VALUES (1, 'j_1', 'train', '{}', 'done')"
                )
            )
            conn.execute(
                sa.text("INSERT INTO model (id, version, params, job_id) VALUES (1, 1, '{}', 1)")
            )
        with pytest.raises(sa.exc.IntegrityError), engine.begin() as conn:
            conn.execute(sa.text("UPDATE job SET status = 'cancelled'"))
        migrate.upgrade(database_url, "0002_worker")
        with engine.begin() as conn:
            # the SQLite table rebuild would have run ON DELETE SET NULL on model.job_id
            assert conn.execute(sa.text("SELECT job_id FROM model")).scalar() == 1
            conn.execute(sa.text("UPDATE job SET status = 'cancelled'"))
            assert conn.execute(sa.text("SELECT installation_id FROM catalog_state")).all() == [
                (None,)
            ]
        migrate.downgrade(database_url, "0001")
        with engine.connect() as conn:
            assert conn.execute(sa.text("SELECT status FROM job")).scalar() == "failed"
            assert conn.execute(sa.text("SELECT job_id FROM model")).scalar() == 1
    finally:
        engine.dispose()


def test_0006_backfills_label_changes_and_model_snapshots(database_url):
    migrate.upgrade(database_url, "0005_model_report")
    engine = make_engine(database_url)
    created, updated = "2026-12-01 10:00:00", "2026-12-02 11:00:00"
    try:
        with engine.begin() as conn:
            for i, label in enumerate(["walk", None]):
                conn.execute(
                    sa.text(
                        "INSERT INTO clip (id, public_id, name, label, format, sha256, size_bytes,"
                        " status, updated_at) VALUES (:i, :pid, 'c', :label, 'bvh', :sha, 1,"
                        " 'ready', :updated)"
                    ),
                    {"i": i + 1, "pid": f"c_{i}", "label": label, "sha": f"{i:064x}",
                     "updated": updated},
                )  # fmt: skip
            conn.execute(
                sa.text(
                    "INSERT INTO model (id, version, params, descriptor, status, n_labeled,"
                    " n_unlabeled, created_at) VALUES (1, 1, '{}', 'vgpd@1', 'ready', 6, 4,"
                    " :created)"
                ),
                {"created": created},
            )
        migrate.upgrade(database_url)
        with engine.connect() as conn:
            changed = conn.execute(
                sa.text("SELECT label, label_changed_at IS NOT NULL FROM clip ORDER BY id")
            ).all()
            assert [(lab, bool(has)) for lab, has in changed] == [("walk", True), (None, False)]
            stamp = conn.execute(
                sa.text("SELECT label_changed_at FROM clip WHERE label IS NOT NULL")
            ).scalar()
            assert str(stamp)[:19] == updated
            snap = conn.execute(sa.text("SELECT snapshot_at, snapshot_clips FROM model")).one()
            assert (str(snap[0])[:19], snap[1]) == (created, 10)
        migrate.downgrade(database_url, "0005_model_report")
        with engine.connect() as conn:
            assert conn.execute(sa.text("SELECT count(*) FROM clip")).scalar() == 2
            columns = {c["name"] for c in sa.inspect(conn).get_columns("model")}
            assert "snapshot_at" not in columns and "snapshot_clips" not in columns
    finally:
        engine.dispose()
