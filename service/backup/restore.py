"""Restoring a backup archive into an empty (or, with ``force``, any) installation."""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from service.backup.database import (
    database_is_empty,
    load_database,
    relative_model_paths,
    requeue_orphan_clips,
    restore_installation_id,
    safe_url,
    sqlite_integrity,
)
from service.backup.manifest import BackupError, Manifest, data_files
from service.backup.verify import read_manifest, verify_archive
from service.fsutil import fsync_dir
from service.settings import Settings

__all__ = ["RestoreSummary", "restore_backup"]

log = logging.getLogger(__name__)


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


def _data_dir_has_files(settings: Settings) -> bool:
    return any(True for _ in data_files(settings))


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
            f"{target_dialect} one ({safe_url(settings.database_url)}): restore it into a "
            f"{manifest.dialect} database"
        )
    if not force:
        if not database_is_empty(settings):
            raise BackupError(
                f"the target database {safe_url(settings.database_url)} is not empty: restore "
                "into an empty database, or pass --force to overwrite it"
            )
        if _data_dir_has_files(settings):
            raise BackupError(
                f"the data folder {settings.data_dir} already holds blobs or models: restore "
                "into an empty folder, or pass --force to overwrite them"
            )
    elif not settings.is_sqlite:
        database_is_empty(settings)  # reachable at all: fail before the archive is unpacked
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".restore-", dir=settings.data_dir) as work:
        staging = Path(work)
        verify_archive(archive, staging)
        staged_db = staging / manifest.database.path
        if manifest.dialect == "sqlite":
            problem = sqlite_integrity(staged_db)
            if problem != "ok":
                raise BackupError(
                    f"{archive}: the SQLite copy fails its integrity check: {problem}"
                )
        load_database(settings, staged_db, force=force)
        relative_model_paths(settings)
        requeued = requeue_orphan_clips(settings)
        restore_installation_id(settings)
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
        safe_url(settings.database_url),
        settings.data_dir,
    )
    return RestoreSummary(
        manifest=manifest,
        database_url=safe_url(settings.database_url),
        data_dir=settings.data_dir,
        requeued=requeued,
    )
