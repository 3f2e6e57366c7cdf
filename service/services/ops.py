"""Operational use cases: readiness and the catalog numbers behind ``/metrics``."""

from __future__ import annotations

import functools

from alembic.runtime.migration import MigrationContext
from sqlalchemy import Engine, text
from sqlalchemy.orm import Session, sessionmaker

from service.db.migrate import head_revision
from service.db.repositories import ClipRepository, JobRepository, ModelRepository
from service.index import SearchIndex
from service.metrics import CatalogStats

__all__ = ["check_ready", "read_catalog_stats", "schema_head"]


@functools.lru_cache(maxsize=1)
def schema_head() -> str | None:
    """Return the newest migration revision (read once from the scripts)."""
    return head_revision()


def check_ready(engine: Engine) -> tuple[bool, str, str | None]:
    """Check that the database answers and its schema is at the newest migration.

    Parameters
    ----------
    engine : Engine
        The app's engine.

    Returns
    -------
    ready : bool
        Whether the service can serve.
    reason : str
        Why not (empty when ready).
    revision : str or None
        The database's schema revision.
    """
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
            revision = MigrationContext.configure(conn).get_current_revision()
    except Exception as exc:  # any failure to reach the database means "not ready"
        return False, f"database does not answer: {type(exc).__name__}: {exc}".strip(), None
    head = schema_head()
    if revision is None:
        return False, f"database schema is not created: run the migrations (head {head})", None
    if revision != head:
        return (
            False,
            f"database schema is at revision {revision}, the code needs {head}: run the migrations",
            revision,
        )
    return True, "", revision


def read_catalog_stats(session_factory: sessionmaker[Session], index: SearchIndex) -> CatalogStats:
    """Read job, clip and model numbers from the database, and this replica's index size."""
    with session_factory() as session, session.begin():
        jobs = JobRepository(session).counts()
        clips = ClipRepository(session).count_by_status()
        active = ModelRepository(session).active()
        version = active.version if active is not None else None
    snapshot = index.peek()
    return CatalogStats(
        jobs=jobs,
        clips=clips,
        active_model_version=version,
        index_size=snapshot.size if snapshot is not None else 0,
    )
