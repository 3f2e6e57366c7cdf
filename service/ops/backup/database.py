"""The database half of a backup: a consistent copy out, a load back in, and the repairs after.

SQLite is copied through its online backup API inside one read transaction; Postgres is dumped
with ``pg_dump --snapshot`` of a ``REPEATABLE READ`` transaction and loaded with ``pg_restore``.
After a load, :func:`relative_model_paths`, :func:`requeue_orphan_clips` and
:func:`restore_installation_id` make the restored rows fit their new installation.
"""

from __future__ import annotations

import logging
import os
import shutil
import sqlite3
import subprocess
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import JSON, TextClause, bindparam, text
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import SQLAlchemyError

from service.core.db.base import UTCDateTime, new_public_id
from service.core.db.engine import make_engine, normalize_url
from service.core.installation import INSTALLATION_FILE, read_database_id, write_installation_file
from service.core.settings import Settings
from service.ops.backup.manifest import PGDUMP_MEMBER, SQLITE_MEMBER, BackupError

__all__ = [
    "database_is_empty",
    "dump_database",
    "load_database",
    "relative_model_paths",
    "requeue_orphan_clips",
    "restore_installation_id",
    "safe_url",
    "sqlite_file",
    "sqlite_integrity",
]

log = logging.getLogger(__name__)

_PG_TIMEOUT_S = 3600.0
_SQLITE_BUSY_TIMEOUT_MS = 30_000


def safe_url(url: str | URL) -> str:
    """Return ``url`` normalised, with its password hidden (for messages and logs)."""
    return normalize_url(url).render_as_string(hide_password=True)


def sqlite_file(url: str | URL) -> Path:
    """Return the file of a SQLite URL.

    Raises
    ------
    BackupError
        For an in-memory database, which has no file to copy.
    """
    database = make_url(url).database
    if not database or database == ":memory:":
        raise BackupError(f"{safe_url(url)}: an in-memory SQLite database cannot be backed up")
    return Path(database).expanduser()


def _sqlite_connect(path: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(path, timeout=_SQLITE_BUSY_TIMEOUT_MS / 1000)
    conn.execute(f"PRAGMA busy_timeout = {_SQLITE_BUSY_TIMEOUT_MS}")
    return conn


def _sqlite_copy_from(src: sqlite3.Connection, target: Path) -> None:
    """Copy the database of connection ``src`` into the file ``target`` (online backup API).

    When ``src`` has a read transaction open, the copy is of that transaction's state; the
    target ends self-contained (rollback journal, no ``-wal`` file beside it).
    """
    dst = _sqlite_connect(target)
    try:
        src.backup(dst)
        dst.execute("PRAGMA journal_mode = DELETE")
        dst.commit()
    finally:
        dst.close()


def _sqlite_copy(source: Path, target: Path) -> None:
    """Copy one SQLite database file into another, in one step (one consistent state)."""
    src = _sqlite_connect(source)
    try:
        _sqlite_copy_from(src, target)
    finally:
        src.close()


def sqlite_integrity(path: Path) -> str:
    """Return ``PRAGMA integrity_check`` of a SQLite file: ``"ok"``, or what is wrong."""
    conn = _sqlite_connect(path)
    try:
        rows = conn.execute("PRAGMA integrity_check").fetchall()
    except sqlite3.DatabaseError as exc:
        return str(exc)
    finally:
        conn.close()
    return "; ".join(str(r[0]) for r in rows)


def _libpq_command(url: str | URL) -> tuple[str, dict[str, str]]:
    """Return a libpq connection string without the password, and the environment carrying it."""
    parsed = normalize_url(url)
    env = dict(os.environ)
    if parsed.password is not None:
        env["PGPASSWORD"] = str(parsed.password)
    conninfo = parsed.set(drivername="postgresql", password=None)
    return conninfo.render_as_string(hide_password=False), env


def _run_pg_tool(args: list[str], env: dict[str, str], what: str) -> None:
    tool = args[0]
    if shutil.which(tool) is None:
        raise BackupError(
            f"{tool} not found on PATH: install the PostgreSQL client tools (the same major "
            "version as the server or newer) to back up or restore a Postgres database"
        )
    try:
        done = subprocess.run(
            args, env=env, capture_output=True, text=True, timeout=_PG_TIMEOUT_S, check=False
        )
    except subprocess.TimeoutExpired as exc:
        raise BackupError(f"{what}: {tool} did not finish within {_PG_TIMEOUT_S:.0f} s") from exc
    if done.returncode != 0:
        message = (done.stderr or done.stdout).strip() or f"exit code {done.returncode}"
        raise BackupError(f"{what}: {tool} failed: {message}")


_COUNTED_TABLES = ("clip", "clip_features", "clip_vector", "job", "model", "feedback_pair")


def _counts(scalar: Callable[[TextClause], Any]) -> tuple[dict[str, int], str | None]:
    """Rows per table and the Alembic revision, read through ``scalar(statement)``.

    ``scalar`` runs in the snapshot's transaction, so the counts describe exactly the database
    copy of the archive.
    """
    counts = {
        table: int(scalar(text(f"SELECT count(*) FROM {table}"))) for table in _COUNTED_TABLES
    }
    revision = scalar(text("SELECT version_num FROM alembic_version"))
    return counts, None if revision is None else str(revision)


def _cannot_read(url: str | URL, exc: Exception) -> BackupError:
    return BackupError(
        f"cannot read the database {safe_url(url)}: {type(exc).__name__}: "
        f"{str(exc).splitlines()[0]} (is it running, and migrated?)"
    )


def dump_database(settings: Settings, target: Path) -> tuple[str, dict[str, int], str | None]:
    """Copy the database to ``target`` as one snapshot, with the counts of that snapshot.

    SQLite: one read transaction on the source connection holds the counts and the whole copy
    (the online backup API uses a read transaction already open on its source connection).
    Postgres: a ``REPEATABLE READ`` transaction reads the counts and exports its snapshot, and
    ``pg_dump --snapshot`` dumps exactly that state while the transaction stays open.

    Returns
    -------
    member : str
        The archive member name of the copy.
    counts : dict
        Rows per table in the copy.
    revision : str or None
        Its Alembic revision.
    """
    url = settings.database_url
    if settings.is_sqlite:
        source = sqlite_file(url)
        if not source.is_file():
            raise BackupError(
                f"no SQLite database at {source} (DATABASE_URL={safe_url(url)}): check the URL"
            )
        try:
            src = _sqlite_connect(source)
        except sqlite3.DatabaseError as exc:
            raise BackupError(f"cannot open the SQLite database {source}: {exc}") from exc
        try:
            src.isolation_level = None  # transactions by hand: BEGIN below, COMMIT after the copy
            try:
                src.execute("BEGIN")
                counts, revision = _counts(lambda stmt: src.execute(stmt.text).fetchone()[0])
            except sqlite3.DatabaseError as exc:
                raise _cannot_read(url, exc) from exc
            try:
                _sqlite_copy_from(src, target)
            except sqlite3.DatabaseError as exc:
                raise BackupError(f"cannot copy the SQLite database {source}: {exc}") from exc
            src.execute("COMMIT")
        finally:
            src.close()
        problem = sqlite_integrity(target)
        if problem != "ok":
            raise BackupError(f"the copy of {source} fails its integrity check: {problem}")
        return SQLITE_MEMBER, counts, revision
    engine = make_engine(url, isolation_level="REPEATABLE READ")
    try:
        try:
            conn = engine.connect()
        except SQLAlchemyError as exc:
            raise _cannot_read(url, exc) from exc
        with conn, conn.begin():
            try:
                snapshot = conn.execute(text("SELECT pg_export_snapshot()")).scalar()
                counts, revision = _counts(lambda stmt: conn.execute(stmt).scalar())
            except SQLAlchemyError as exc:
                raise _cannot_read(url, exc) from exc
            conninfo, env = _libpq_command(url)
            _run_pg_tool(
                ["pg_dump", "--format=custom", "--no-owner", "--no-privileges"]
                + ["--snapshot", str(snapshot), "--file", str(target), "--dbname", conninfo],
                env,
                f"dumping {safe_url(url)}",
            )
    finally:
        engine.dispose()
    return PGDUMP_MEMBER, counts, revision


def database_is_empty(settings: Settings) -> bool:
    """Whether the target database holds no table yet (a missing SQLite file counts as empty).

    Raises
    ------
    BackupError
        When the file is not a SQLite database, or the Postgres database cannot be reached.
    """
    url = settings.database_url
    if settings.is_sqlite:
        path = sqlite_file(url)
        if not path.exists() or path.stat().st_size == 0:
            return True
        db = _sqlite_connect(path)
        try:
            n = db.execute("SELECT count(*) FROM sqlite_master WHERE type = 'table'").fetchone()
        except sqlite3.DatabaseError as exc:
            raise BackupError(f"{path} exists and is not a SQLite database: {exc}") from exc
        finally:
            db.close()
        return int(n[0]) == 0
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            n = conn.execute(
                text(
                    "SELECT count(*) FROM pg_catalog.pg_class c "
                    "JOIN pg_catalog.pg_namespace ns ON ns.oid = c.relnamespace "
                    "WHERE c.relkind IN ('r', 'p', 'v', 'm', 'S') "
                    "AND ns.nspname NOT IN ('pg_catalog', 'information_schema') "
                    "AND ns.nspname NOT LIKE 'pg_toast%'"
                )
            ).scalar()
    except SQLAlchemyError as exc:
        raise BackupError(
            f"cannot reach the target database {safe_url(url)}: {type(exc).__name__}: "
            f"{str(exc).splitlines()[0]} (create it empty first: createdb <name>)"
        ) from exc
    finally:
        engine.dispose()
    return int(n or 0) == 0


def load_database(settings: Settings, staged: Path, *, force: bool) -> None:
    """Load a verified database copy (``staged``) into the target of ``settings``.

    SQLite: the copy replaces the file (backup API). Postgres: ``pg_restore`` in one
    transaction, dropping the dump's objects first when ``force`` is given.
    """
    url = settings.database_url
    if settings.is_sqlite:
        target = sqlite_file(url)
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            _sqlite_copy(staged, target)
        except sqlite3.DatabaseError as exc:
            raise BackupError(f"cannot write the SQLite database {target}: {exc}") from exc
        return
    conninfo, env = _libpq_command(url)
    args = ["pg_restore", "--no-owner", "--no-privileges", "--exit-on-error"]
    args += ["--single-transaction"]
    if force:
        args += ["--clean", "--if-exists"]
    _run_pg_tool(args + ["--dbname", conninfo, str(staged)], env, f"restoring {safe_url(url)}")


def relative_model_paths(settings: Settings) -> None:
    """Point every model row at its file relative to the data folder (``models/<version>.npz``)."""
    engine = make_engine(settings.database_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "UPDATE model SET file_path = 'models/' || CAST(version AS VARCHAR) || '.npz' "
                    "WHERE file_path IS NOT NULL"
                )
            )
    finally:
        engine.dispose()


_ORPHAN_CLIPS = text(
    "SELECT id FROM clip WHERE status IN ('queued', 'processing') AND deleted_at IS NULL "
    "AND id NOT IN (SELECT clip_id FROM job WHERE kind = 'ingest' "
    "AND status IN ('queued', 'running') AND clip_id IS NOT NULL) ORDER BY id"
)


_REQUEUE = text(
    "INSERT INTO job (public_id, kind, payload, status, attempts, max_attempts, run_after, "
    "progress, clip_id, created_at) VALUES (:public_id, 'ingest', :payload, 'queued', 0, "
    ":max_attempts, :now, 0, :clip_id, :now)"
).bindparams(bindparam("payload", type_=JSON), bindparam("now", type_=UTCDateTime))


def requeue_orphan_clips(settings: Settings) -> int:
    """Queue an ingest job for every live clip left ``queued`` or ``processing`` without one.

    A consistent snapshot has none; an archive of an earlier version (whose copy was not one
    snapshot) could, and such a clip would wait for ever. Plain SQL on the columns of the first
    schema revision, so that an archive of an older schema is repaired too.

    Returns
    -------
    int
        The clips queued again.
    """
    engine = make_engine(settings.database_url)
    try:
        with engine.begin() as conn:
            orphans = [int(r[0]) for r in conn.execute(_ORPHAN_CLIPS)]
            now = datetime.now(UTC)
            for clip_id in orphans:
                conn.execute(
                    _REQUEUE,
                    {
                        "public_id": new_public_id("j"),
                        "payload": {"clip_id": clip_id},
                        "max_attempts": settings.job_max_attempts,
                        "clip_id": clip_id,
                        "now": now,
                    },
                )
    finally:
        engine.dispose()
    if orphans:
        log.warning(
            "restore: %d clip(s) were queued or processing without an ingest job in the archive; "
            "queued again (clip ids %s)",
            len(orphans),
            ", ".join(map(str, orphans[:20])) + (" …" if len(orphans) > 20 else ""),
        )
    return len(orphans)


def restore_installation_id(settings: Settings) -> None:
    """Write the restored database's installation id into the data folder (or drop a stale one).

    A database restored from an archive older than the id has none: the file is removed, and
    the first start ties the two (see :mod:`service.core.installation`).
    """
    engine = make_engine(settings.database_url)
    try:
        installation_id = read_database_id(engine)
    except SQLAlchemyError:
        installation_id = None  # the archive's schema predates the id
    finally:
        engine.dispose()
    if installation_id is not None:
        write_installation_file(settings.data_dir, installation_id)
    else:
        (settings.data_dir / INSTALLATION_FILE).unlink(missing_ok=True)
