"""Backups of an installation: the database, the blob store and the model files in one archive.

:func:`create_backup` writes a single tar file (gzip-compressed) holding

- ``manifest.json``: the archive format and version, the database dialect, the schema revision,
  counts, and the path, size and SHA-256 of every other member;
- ``database.sqlite3`` (a copy taken through SQLite's online backup API, so it is consistent
  while the service writes) or ``database.pgdump`` (``pg_dump --format=custom``, one snapshot);
- ``data/blobs/<sha256[:2]>/<sha256>``: every stored upload;
- ``data/models/<version>.npz``: every model file.

The database is copied first, then the files: uploads are stored before their clip row commits
and model files before their row says ``ready``, so every file the copied database names is
already on disk when the folder is read. Temporary files of the stores (a crashed upload's
``.incoming-*``, a model being written) are not taken. The generated ``admin_token`` file is not
taken either: an archive is not a place for credentials, and the restored installation generates
its own token (or reads ``KINEMETRIC_ADMIN_TOKEN``). The archive is written under a temporary
name in the destination folder, flushed and renamed, so an interrupted backup leaves no file
with the final name.

:func:`restore_backup` verifies the whole archive first (the manifest, every member's size and
hash, no member outside the expected layout), then loads the database (a SQLite copy through the
backup API, or ``pg_restore`` into an empty Postgres database), then moves the files into the
data folder. A target that already holds data is refused unless ``force`` is given. Model rows
name their file relative to the data folder afterwards, so the restored installation reads the
restored files wherever its data folder now lives.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import re
import shutil
import sqlite3
import subprocess
import tarfile
import tempfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO, cast

from sqlalchemy import JSON, TextClause, bindparam, text
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import SQLAlchemyError

from service.db.base import UTCDateTime, new_public_id
from service.db.engine import make_engine, normalize_url
from service.fsutil import AtomicFile, fsync_dir, sha256_file
from service.installation import INSTALLATION_FILE, read_database_id, write_installation_file
from service.settings import Settings

__all__ = [
    "ARCHIVE_FORMAT",
    "ARCHIVE_VERSION",
    "MANIFEST_NAME",
    "ArchiveEntry",
    "BackupError",
    "BackupSummary",
    "Manifest",
    "RestoreSummary",
    "create_backup",
    "read_manifest",
    "restore_backup",
    "verify_archive",
]

log = logging.getLogger(__name__)

#: Value of ``manifest["format"]``.
ARCHIVE_FORMAT = "kinemetric-backup"
#: Layout version of the archive, checked on restore.
ARCHIVE_VERSION = 1
#: Name of the manifest member.
MANIFEST_NAME = "manifest.json"

_SQLITE_MEMBER = "database.sqlite3"
_PGDUMP_MEMBER = "database.pgdump"
_BLOB_MEMBER = re.compile(r"data/blobs/([0-9a-f]{2})/([0-9a-f]{64})")
_MODEL_MEMBER = re.compile(r"data/models/([1-9][0-9]*)\.npz")
_CHUNK_BYTES = 1 << 20
_PG_TIMEOUT_S = 3600.0
_SQLITE_BUSY_TIMEOUT_MS = 30_000


class BackupError(RuntimeError):
    """A backup or restore cannot proceed; the message says what is wrong and what to do."""


@dataclass(frozen=True)
class ArchiveEntry:
    """One file of an archive, as the manifest lists it.

    Attributes
    ----------
    path : str
        Member name inside the archive (``data/blobs/ab/ab…``, ``database.sqlite3``…).
    size : int
        Size in bytes.
    sha256 : str
        Hex digest of the content.
    """

    path: str
    size: int
    sha256: str


@dataclass(frozen=True)
class Manifest:
    """What an archive holds.

    Attributes
    ----------
    dialect : {"sqlite", "postgresql"}
        Database the archive was taken from (and can be restored into).
    schema_revision : str or None
        Alembic revision of the database when it was copied.
    created_at : str
        ISO 8601 UTC time of the backup.
    database : ArchiveEntry
        The database copy or dump.
    files : tuple of ArchiveEntry
        Blobs and model files.
    counts : dict
        Rows per table at backup time (``clip``, ``model``, ``job``…), for the operator.
    """

    dialect: str
    schema_revision: str | None
    created_at: str
    database: ArchiveEntry
    files: tuple[ArchiveEntry, ...]
    counts: dict[str, int]

    def to_json(self) -> bytes:
        """Return the manifest document, UTF-8 JSON."""
        doc = {
            "format": ARCHIVE_FORMAT,
            "format_version": ARCHIVE_VERSION,
            "created_at": self.created_at,
            "database": {
                "dialect": self.dialect,
                "schema_revision": self.schema_revision,
                **_entry_dict(self.database),
            },
            "counts": self.counts,
            "files": [_entry_dict(e) for e in self.files],
        }
        return (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode()

    @classmethod
    def from_json(cls, data: bytes, *, where: str) -> Manifest:
        """Parse and check a manifest document.

        Parameters
        ----------
        data : bytes
            The ``manifest.json`` member.
        where : str
            The archive's path, for messages.

        Raises
        ------
        BackupError
            When the document is not a manifest of this format.
        """
        try:
            doc = json.loads(data)
            if doc.get("format") != ARCHIVE_FORMAT:
                raise BackupError(
                    f"{where}: not a Kinemetric backup (format {doc.get('format')!r})"
                )
            if doc.get("format_version") != ARCHIVE_VERSION:
                raise BackupError(
                    f"{where}: backup format version {doc.get('format_version')!r} is not "
                    f"supported (this version reads {ARCHIVE_VERSION})"
                )
            db = doc["database"]
            dialect = db["dialect"]
            if dialect not in ("sqlite", "postgresql"):
                raise BackupError(f"{where}: unknown database dialect {dialect!r} in the manifest")
            database = _entry_from(db)
            files = tuple(_entry_from(e) for e in doc["files"])
            counts = {str(k): int(v) for k, v in dict(doc.get("counts") or {}).items()}
            return cls(
                dialect=dialect,
                schema_revision=db.get("schema_revision"),
                created_at=str(doc.get("created_at", "")),
                database=database,
                files=files,
                counts=counts,
            )
        except BackupError:
            raise
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise BackupError(f"{where}: the manifest is malformed ({exc})") from exc


@dataclass(frozen=True)
class BackupSummary:
    """What :func:`create_backup` wrote.

    Attributes
    ----------
    path : Path
        The archive.
    size_bytes : int
        Its size.
    manifest : Manifest
        Its manifest.
    """

    path: Path
    size_bytes: int
    manifest: Manifest

    @property
    def n_blobs(self) -> int:
        """Blob files in the archive."""
        return sum(1 for e in self.manifest.files if e.path.startswith("data/blobs/"))

    @property
    def n_models(self) -> int:
        """Model files in the archive."""
        return sum(1 for e in self.manifest.files if e.path.startswith("data/models/"))


@dataclass(frozen=True)
class RestoreSummary:
    """What :func:`restore_backup` restored.

    Attributes
    ----------
    manifest : Manifest
        The archive's manifest.
    database_url : str
        Where the database went (password hidden).
    data_dir : Path
        Where the files went.
    requeued : int
        Clips found ``queued`` or ``processing`` without an ingest job, and queued again.
    """

    manifest: Manifest
    database_url: str
    data_dir: Path
    requeued: int = 0


def _entry_dict(entry: ArchiveEntry) -> dict[str, Any]:
    return {"path": entry.path, "size": entry.size, "sha256": entry.sha256}


def _entry_from(doc: dict[str, Any]) -> ArchiveEntry:
    sha = str(doc["sha256"])
    if not re.fullmatch(r"[0-9a-f]{64}", sha):
        raise ValueError(f"bad sha256 {sha!r} for {doc.get('path')!r}")
    size = int(doc["size"])
    if size < 0:
        raise ValueError(f"negative size for {doc.get('path')!r}")
    return ArchiveEntry(path=str(doc["path"]), size=size, sha256=sha)


def _safe_url(url: str | URL) -> str:
    return normalize_url(url).render_as_string(hide_password=True)


# ------------------------------------------------------------------------------------ database
def _sqlite_file(url: str | URL) -> Path:
    database = make_url(url).database
    if not database or database == ":memory:":
        raise BackupError(f"{_safe_url(url)}: an in-memory SQLite database cannot be backed up")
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


def _sqlite_integrity(path: Path) -> str:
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


_COUNTED_TABLES = ("clip", "clip_features", "job", "model")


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
        f"cannot read the database {_safe_url(url)}: {type(exc).__name__}: "
        f"{str(exc).splitlines()[0]} (is it running, and migrated?)"
    )


def _dump_database(settings: Settings, target: Path) -> tuple[str, dict[str, int], str | None]:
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
        source = _sqlite_file(url)
        if not source.is_file():
            raise BackupError(
                f"no SQLite database at {source} (DATABASE_URL={_safe_url(url)}): check the URL"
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
        problem = _sqlite_integrity(target)
        if problem != "ok":
            raise BackupError(f"the copy of {source} fails its integrity check: {problem}")
        return _SQLITE_MEMBER, counts, revision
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
                f"dumping {_safe_url(url)}",
            )
    finally:
        engine.dispose()
    return _PGDUMP_MEMBER, counts, revision


def _database_is_empty(settings: Settings) -> bool:
    url = settings.database_url
    if settings.is_sqlite:
        path = _sqlite_file(url)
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
            f"cannot reach the target database {_safe_url(url)}: {type(exc).__name__}: "
            f"{str(exc).splitlines()[0]} (create it empty first: createdb <name>)"
        ) from exc
    finally:
        engine.dispose()
    return int(n or 0) == 0


def _load_database(settings: Settings, staged: Path, *, force: bool) -> None:
    url = settings.database_url
    if settings.is_sqlite:
        target = _sqlite_file(url)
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
    _run_pg_tool(args + ["--dbname", conninfo, str(staged)], env, f"restoring {_safe_url(url)}")


def _relative_model_paths(settings: Settings) -> None:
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


def _requeue_orphan_clips(settings: Settings) -> int:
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


def _restore_installation_id(settings: Settings) -> None:
    """Write the restored database's installation id into the data folder (or drop a stale one).

    A database restored from an archive older than the id has none: the file is removed, and
    the first start ties the two (see :mod:`service.installation`).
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


# ------------------------------------------------------------------------------------ archives
def _data_files(settings: Settings) -> Iterator[tuple[str, Path]]:
    """Yield ``(member name, path)`` of every final-named blob and model file, sorted."""
    blobs = settings.blob_dir
    if blobs.is_dir():
        for path in sorted(blobs.glob("??/*")):
            name = f"data/blobs/{path.parent.name}/{path.name}"
            if path.is_file() and _BLOB_MEMBER.fullmatch(name):
                yield name, path
    models = settings.model_dir
    if models.is_dir():
        for path in sorted(models.glob("*.npz"), key=lambda p: (len(p.name), p.name)):
            name = f"data/models/{path.name}"
            if path.is_file() and _MODEL_MEMBER.fullmatch(name):
                yield name, path


def _add_member(tar: tarfile.TarFile, name: str, fh: BinaryIO | _Checked, size: int) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mode = size, 0o644
    info.mtime = int(datetime.now(UTC).timestamp())
    tar.addfile(info, cast(BinaryIO, fh))  # tarfile only calls read(), which _Checked has


def create_backup(
    settings: Settings, out: str | os.PathLike[str], *, force: bool = False
) -> BackupSummary:
    """Write a backup archive of the database, the blob store and the model files.

    Safe while the service runs: the database is copied as one consistent state, and every file
    it names was written before (see the module docstring).

    Parameters
    ----------
    settings : Settings
        ``database_url`` and ``data_dir`` of the installation.
    out : path
        The archive to write (conventionally ``*.tar.gz``).
    force : bool
        Replace ``out`` when it exists.

    Returns
    -------
    BackupSummary
        The archive, its size and its manifest.

    Raises
    ------
    BackupError
        When the database cannot be read, a file changes while it is copied, or ``out`` exists
        (without ``force``).
    """
    out = Path(out)
    if out.exists() and not force:
        raise BackupError(f"{out} exists: choose another name, or pass --force to replace it")
    if out.is_dir():
        raise BackupError(f"{out} is a folder: give the archive's file name")
    if not out.parent.is_dir():
        raise BackupError(f"folder {out.parent} does not exist")
    if settings.is_sqlite and not _sqlite_file(settings.database_url).is_file():
        # Checked before anything connects: connecting would create an empty database.
        raise BackupError(
            f"no SQLite database at {_sqlite_file(settings.database_url)} "
            f"(DATABASE_URL={_safe_url(settings.database_url)}): check the URL"
        )
    created_at = datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")
    from service.blobstore import BlobStore
    from service.services.blobs import backup_running

    with (
        backup_running(BlobStore(settings.blob_dir)),  # no blob collection until the files are in
        tempfile.TemporaryDirectory(prefix=".kinemetric-backup-", dir=out.parent) as work,
    ):
        dump = Path(work) / "database"
        member, counts, revision = _dump_database(settings, dump)
        db_sha, db_size = sha256_file(dump)
        files = []
        for name, path in _data_files(settings):
            sha, size = sha256_file(path)
            if name.startswith("data/blobs/") and sha != path.name:
                raise BackupError(
                    f"blob {path} does not hold the content its name says (sha256 {sha}): the "
                    "blob store is damaged; restore that file from an older backup or delete "
                    "the clip"
                )
            files.append((ArchiveEntry(name, size, sha), path))
        manifest = Manifest(
            dialect="sqlite" if settings.is_sqlite else "postgresql",
            schema_revision=revision,
            created_at=created_at,
            database=ArchiveEntry(member, db_size, db_sha),
            files=tuple(entry for entry, _ in files),
            counts=counts,
        )
        with AtomicFile(out.parent, prefix=f".{out.name}.", suffix=".partial") as tmp:
            with tarfile.open(fileobj=tmp.file, mode="w:gz", compresslevel=6) as tar:
                doc = manifest.to_json()
                _add_member(tar, MANIFEST_NAME, io.BytesIO(doc), len(doc))
                with dump.open("rb") as fh:
                    _add_member(tar, member, fh, db_size)
                for entry, path in files:
                    with path.open("rb") as fh:
                        _add_member(tar, entry.path, _Checked(fh, entry), entry.size)
            tmp.commit(out, mode=0o600)  # the database holds the clips' labels and names
    summary = BackupSummary(path=out, size_bytes=out.stat().st_size, manifest=manifest)
    log.info(
        "backup %s: %s database, %d blobs, %d models, %d bytes",
        out,
        manifest.dialect,
        summary.n_blobs,
        summary.n_models,
        summary.size_bytes,
    )
    return summary


class _Checked:
    """A reader that checks the bytes it passes on against an archive entry (size and hash)."""

    def __init__(self, fh: BinaryIO, entry: ArchiveEntry) -> None:
        self._fh, self._entry = fh, entry
        self._digest, self._size = hashlib.sha256(), 0

    def read(self, size: int = -1) -> bytes:
        """Read like the file, raising when the content differs from the entry."""
        data = self._fh.read(size)
        self._digest.update(data)
        self._size += len(data)
        if self._size > self._entry.size or (
            self._size == self._entry.size and self._digest.hexdigest() != self._entry.sha256
        ):
            raise BackupError(f"{self._entry.path} changed while the backup was copying it")
        return data


def read_manifest(archive: str | os.PathLike[str]) -> Manifest:
    """Return the manifest of an archive (without checking the other members).

    Raises
    ------
    BackupError
        When the file is missing, not a tar archive, or has no valid manifest.
    """
    archive = Path(archive)
    with _open_archive(archive) as tar:
        return _manifest_of(tar, archive)


@contextlib.contextmanager
def _open_archive(archive: Path) -> Iterator[tarfile.TarFile]:
    if not archive.is_file():
        raise BackupError(f"backup archive {archive} not found")
    try:
        tar = tarfile.open(archive, mode="r:*")  # noqa: SIM115 - closed in the finally below
    except (tarfile.TarError, OSError, EOFError) as exc:
        raise BackupError(f"{archive} is not a readable backup archive: {exc}") from exc
    try:
        yield tar
    except (tarfile.TarError, OSError, EOFError, zlib.error) as exc:
        raise BackupError(f"{archive} is truncated or corrupt: {exc}") from exc
    finally:
        tar.close()


def _manifest_of(tar: tarfile.TarFile, archive: Path) -> Manifest:
    try:
        member = tar.getmember(MANIFEST_NAME)
    except KeyError:
        raise BackupError(f"{archive} has no {MANIFEST_NAME}: not a Kinemetric backup") from None
    fh = tar.extractfile(member)
    if fh is None:
        raise BackupError(f"{archive}: {MANIFEST_NAME} is not a regular file")
    return Manifest.from_json(fh.read(), where=str(archive))


def verify_archive(
    archive: str | os.PathLike[str], staging: str | os.PathLike[str] | None = None
) -> Manifest:
    """Check every member of an archive against its manifest, optionally extracting it.

    Parameters
    ----------
    archive : path
        The backup archive.
    staging : path, optional
        An empty folder: each member is written there under its member name while it is
        checked. Without it, the members are only read.

    Returns
    -------
    Manifest
        The archive's manifest.

    Raises
    ------
    BackupError
        When a member is missing, unexpected, outside the layout, or differs from the manifest
        in size or hash; or when the archive is unreadable.
    """
    archive = Path(archive)
    with _open_archive(archive) as tar:
        manifest = _manifest_of(tar, archive)
        expected = {e.path: e for e in (manifest.database, *manifest.files)}
        if manifest.database.path not in (_SQLITE_MEMBER, _PGDUMP_MEMBER):
            raise BackupError(f"{archive}: unexpected database member {manifest.database.path!r}")
        for entry in manifest.files:
            blob = _BLOB_MEMBER.fullmatch(entry.path)
            if blob is None and _MODEL_MEMBER.fullmatch(entry.path) is None:
                raise BackupError(
                    f"{archive}: the manifest lists {entry.path!r}, outside the layout"
                )
            if blob is not None and (
                blob.group(2) != entry.sha256 or blob.group(1) != blob.group(2)[:2]
            ):
                raise BackupError(f"{archive}: blob {entry.path} is listed with another hash")
        seen: set[str] = set()
        for member in tar:
            if member.name == MANIFEST_NAME:
                continue
            listed = expected.get(member.name)
            if listed is None:
                raise BackupError(f"{archive}: member {member.name!r} is not in the manifest")
            if member.name in seen:
                raise BackupError(f"{archive}: member {member.name!r} appears twice")
            if not member.isfile():
                raise BackupError(f"{archive}: member {member.name!r} is not a regular file")
            seen.add(member.name)
            _check_member(tar, member, listed, archive, staging)
        missing = sorted(set(expected) - seen)
        if missing:
            shown = ", ".join(missing[:5]) + (" …" if len(missing) > 5 else "")
            raise BackupError(
                f"{archive} is incomplete: {len(missing)} file(s) of the manifest are missing "
                f"({shown})"
            )
    return manifest


def _check_member(
    tar: tarfile.TarFile,
    member: tarfile.TarInfo,
    entry: ArchiveEntry,
    archive: Path,
    staging: str | os.PathLike[str] | None,
) -> None:
    fh = tar.extractfile(member)
    if fh is None:  # pragma: no cover - isfile() was checked
        raise BackupError(f"{archive}: member {member.name!r} cannot be read")
    digest, size = hashlib.sha256(), 0
    out: BinaryIO | None = None
    if staging is not None:
        target = Path(staging) / member.name
        target.parent.mkdir(parents=True, exist_ok=True)
        out = target.open("wb")
    try:
        while chunk := fh.read(_CHUNK_BYTES):
            digest.update(chunk)
            size += len(chunk)
            if size > entry.size:  # stop early: a forged member must not fill the disk
                break
            if out is not None:
                out.write(chunk)
        if out is not None:
            out.flush()
            os.fsync(out.fileno())
    finally:
        if out is not None:
            out.close()
    if size != entry.size or digest.hexdigest() != entry.sha256:
        raise BackupError(
            f"{archive}: {member.name} is corrupt (sha256 {digest.hexdigest()}, {size} bytes; "
            f"the manifest says {entry.sha256}, {entry.size} bytes)"
        )


def _data_dir_has_files(settings: Settings) -> bool:
    return any(True for _ in _data_files(settings))


def restore_backup(
    settings: Settings, archive: str | os.PathLike[str], *, force: bool = False
) -> RestoreSummary:
    """Restore an archive into the database and data folder of ``settings``.

    The archive is verified whole before anything is written. Stop every API process and
    worker of the target installation first.

    Parameters
    ----------
    settings : Settings
        Target ``database_url`` (an empty database: a missing or empty SQLite file, or an empty
        Postgres database that exists) and ``data_dir``.
    archive : path
        A file written by :func:`create_backup`.
    force : bool
        Restore over a database or data folder that holds data: SQLite is overwritten, Postgres
        objects of the dump are dropped and recreated (``pg_restore --clean``), and files of the
        archive replace those of the same name.

    Returns
    -------
    RestoreSummary
        The manifest and the targets.

    Raises
    ------
    BackupError
        For a missing or corrupt archive, an unreachable or non-empty target (without
        ``force``), or an archive of the other database kind.
    """
    archive = Path(archive)
    manifest = read_manifest(archive)
    target_dialect = "sqlite" if settings.is_sqlite else "postgresql"
    if manifest.dialect != target_dialect:
        raise BackupError(
            f"{archive} holds a {manifest.dialect} database but DATABASE_URL names a "
            f"{target_dialect} one ({_safe_url(settings.database_url)}): restore it into a "
            f"{manifest.dialect} database"
        )
    if not force:
        if not _database_is_empty(settings):
            raise BackupError(
                f"the target database {_safe_url(settings.database_url)} is not empty: restore "
                "into an empty database, or pass --force to overwrite it"
            )
        if _data_dir_has_files(settings):
            raise BackupError(
                f"the data folder {settings.data_dir} already holds blobs or models: restore "
                "into an empty folder, or pass --force to overwrite them"
            )
    elif not settings.is_sqlite:
        _database_is_empty(settings)  # reachable at all: fail before the archive is unpacked
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".restore-", dir=settings.data_dir) as work:
        staging = Path(work)
        verify_archive(archive, staging)
        staged_db = staging / manifest.database.path
        if manifest.dialect == "sqlite":
            problem = _sqlite_integrity(staged_db)
            if problem != "ok":
                raise BackupError(
                    f"{archive}: the SQLite copy fails its integrity check: {problem}"
                )
        _load_database(settings, staged_db, force=force)
        _relative_model_paths(settings)
        requeued = _requeue_orphan_clips(settings)
        _restore_installation_id(settings)
        for entry in manifest.files:
            target = settings.data_dir / entry.path.removeprefix("data/")
            target.parent.mkdir(parents=True, exist_ok=True)
            os.chmod(staging / entry.path, 0o644)
            os.replace(staging / entry.path, target)
        for folder in {
            settings.blob_dir,
            settings.model_dir,
            *((settings.data_dir / e.path.removeprefix("data/")).parent for e in manifest.files),
        }:
            if folder.is_dir():
                fsync_dir(folder)
    log.info(
        "restored %s (%s, %d files) into %s and %s",
        archive,
        manifest.dialect,
        len(manifest.files),
        _safe_url(settings.database_url),
        settings.data_dir,
    )
    return RestoreSummary(
        manifest=manifest,
        database_url=_safe_url(settings.database_url),
        data_dir=settings.data_dir,
        requeued=requeued,
    )
