"""Writing a backup archive while the service runs."""

from __future__ import annotations

import hashlib
import io
import logging
import os
import tarfile
import tempfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import BinaryIO, cast

from service.backup.database import dump_database, safe_url, sqlite_file
from service.backup.manifest import (
    MANIFEST_NAME,
    ArchiveEntry,
    BackupError,
    DatabaseEntry,
    Manifest,
    data_files,
)
from service.fsutil import AtomicFile, sha256_file
from service.settings import Settings

__all__ = ["BackupSummary", "create_backup"]

log = logging.getLogger(__name__)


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
    if settings.is_sqlite and not sqlite_file(settings.database_url).is_file():
        # Checked before anything connects: connecting would create an empty database.
        raise BackupError(
            f"no SQLite database at {sqlite_file(settings.database_url)} "
            f"(DATABASE_URL={safe_url(settings.database_url)}): check the URL"
        )
    created_at = datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")
    from service.blobstore import BlobStore
    from service.services.blobs import backup_running

    with (
        backup_running(BlobStore(settings.blob_dir)),  # no blob collection until the files are in
        tempfile.TemporaryDirectory(prefix=".kinemetric-backup-", dir=out.parent) as work,
    ):
        dump = Path(work) / "database"
        member, counts, revision = dump_database(settings, dump)
        db_sha, db_size = sha256_file(dump)
        files = []
        for name, path in data_files(settings):
            sha, size = sha256_file(path)
            if name.startswith("data/blobs/") and sha != path.name:
                raise BackupError(
                    f"blob {path} does not hold the content its name says (sha256 {sha}): the "
                    "blob store is damaged; restore that file from an older backup or delete "
                    "the clip"
                )
            files.append((ArchiveEntry(path=name, size=size, sha256=sha), path))
        manifest = Manifest(
            created_at=created_at,
            database=DatabaseEntry(
                path=member,
                size=db_size,
                sha256=db_sha,
                dialect="sqlite" if settings.is_sqlite else "postgresql",
                schema_revision=revision,
            ),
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
