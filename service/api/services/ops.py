"""Operational use cases: readiness and the catalog numbers behind ``/metrics``."""

from __future__ import annotations

import functools
import logging

from alembic.runtime.migration import MigrationContext
from sqlalchemy import Engine, text
from sqlalchemy.orm import Session, sessionmaker

from service.api.metrics import CatalogStats
from service.core.blobstore import BlobStore
from service.core.db.migrate import head_revision
from service.core.db.queue import JobRepository
from service.core.db.repositories import ClipRepository, ModelRepository
from service.core.index import IndexSnapshot, SearchIndex
from service.core.modelstore import ModelStore

__all__ = ["check_ready", "read_catalog_stats", "remove_stale_temporaries", "schema_head"]

log = logging.getLogger(__name__)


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
    try:
        # Brought up to the catalog version first: the gauge used to show the size as of the
        # last search, so it stayed stale (0 after a start) until someone searched.
        snapshot: IndexSnapshot | None = index.current()
    except Exception:  # a failed rebuild must not hide the other gauges; searches report it
        log.warning("search index could not be brought up to date for /metrics", exc_info=True)
        snapshot = index.peek()
    return CatalogStats(
        jobs=jobs,
        clips=clips,
        active_model_version=version,
        index_size=snapshot.size if snapshot is not None else 0,
        index_excluded=index.excluded_clips,
        index_missing=snapshot.n_missing if snapshot is not None else 0,
        index_descriptor=snapshot.descriptor if snapshot is not None else None,
    )


def remove_stale_temporaries(
    blobs: BlobStore, models: ModelStore, *, older_than_s: float, now: float | None = None
) -> int:
    """Remove the blob and model store temporaries a killed process left behind.

    Uploads are held in memory until they are stored, so these two stores' temporaries
    (``blobs/.incoming-*`` and ``models/.<version>-*.npz``) are the only files a killed API or
    worker leaves. Only files older than ``older_than_s`` go: another replica's write in
    progress is younger.

    Parameters
    ----------
    blobs : BlobStore
        The upload store.
    models : ModelStore
        The model store.
    older_than_s : float
        Minimum age in seconds (``KINEMETRIC_STALE_TEMP_AGE_S``).
    now : float, optional
        The current time as a Unix timestamp; default the clock.

    Returns
    -------
    int
        Files removed.
    """
    removed = blobs.remove_stale_temporaries(older_than_s, now=now)
    removed += models.remove_stale_temporaries(older_than_s, now=now)
    if removed:
        log.info("removed %d stale temporary file(s) older than %.0f s", removed, older_than_s)
    return removed
