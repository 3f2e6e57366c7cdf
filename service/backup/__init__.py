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

The package follows those steps: :mod:`~service.backup.manifest` (the layout and the pydantic
model of ``manifest.json``), :mod:`~service.backup.database` (copy, load and the repairs after
a load), :mod:`~service.backup.create`, :mod:`~service.backup.verify` and
:mod:`~service.backup.restore`. ``kinemetric backup`` and ``kinemetric restore``
(:mod:`service.backup_cli`) call the functions exported here.
"""

from __future__ import annotations

from service.backup.create import BackupSummary, create_backup
from service.backup.manifest import (
    ARCHIVE_FORMAT,
    ARCHIVE_VERSION,
    MANIFEST_NAME,
    ArchiveEntry,
    BackupError,
    DatabaseEntry,
    Manifest,
)
from service.backup.restore import RestoreSummary, restore_backup
from service.backup.verify import read_manifest, verify_archive

__all__ = [
    "ARCHIVE_FORMAT",
    "ARCHIVE_VERSION",
    "MANIFEST_NAME",
    "ArchiveEntry",
    "BackupError",
    "BackupSummary",
    "DatabaseEntry",
    "Manifest",
    "RestoreSummary",
    "create_backup",
    "read_manifest",
    "restore_backup",
    "verify_archive",
]
