"""What a backup archive holds: its layout and its manifest (a pydantic model of ``manifest.json``).

The archive's members are ``manifest.json``, one database copy (:data:`SQLITE_MEMBER` or
:data:`PGDUMP_MEMBER`), and the data files under ``data/`` named by :data:`BLOB_MEMBER` and
:data:`MODEL_MEMBER`. The manifest lists every member but itself with its size and SHA-256.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Final, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.settings import Settings

__all__ = [
    "ARCHIVE_FORMAT",
    "ARCHIVE_VERSION",
    "BLOB_MEMBER",
    "CHUNK_BYTES",
    "MANIFEST_NAME",
    "MODEL_MEMBER",
    "PGDUMP_MEMBER",
    "SQLITE_MEMBER",
    "ArchiveEntry",
    "BackupError",
    "DatabaseEntry",
    "Manifest",
    "data_files",
]

#: Value of ``manifest["format"]``.
ARCHIVE_FORMAT: Final = "kinemetric-backup"
#: Layout version of the archive, checked on restore.
ARCHIVE_VERSION: Final = 1
#: Name of the manifest member.
MANIFEST_NAME = "manifest.json"
#: Member of a SQLite database copy.
SQLITE_MEMBER = "database.sqlite3"
#: Member of a Postgres dump (``pg_dump --format=custom``).
PGDUMP_MEMBER = "database.pgdump"
#: Member names of blobs (``data/blobs/<sha256[:2]>/<sha256>``) and model files.
BLOB_MEMBER = re.compile(r"data/blobs/([0-9a-f]{2})/([0-9a-f]{64})")
MODEL_MEMBER = re.compile(r"data/models/([1-9][0-9]*)\.npz")
#: Bytes read at a time while a member is hashed.
CHUNK_BYTES = 1 << 20


class BackupError(RuntimeError):
    """A backup or restore cannot proceed; the message says what is wrong and what to do."""


class ArchiveEntry(BaseModel):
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

    model_config = ConfigDict(frozen=True)

    path: str
    size: int = Field(ge=0)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


class DatabaseEntry(ArchiveEntry):
    """The database member, with the database it was taken from.

    Attributes
    ----------
    dialect : {"sqlite", "postgresql"}
        Database the archive was taken from (and can be restored into).
    schema_revision : str or None
        Alembic revision of the database when it was copied.
    """

    dialect: Literal["sqlite", "postgresql"]
    schema_revision: str | None = None


class Manifest(BaseModel):
    """What an archive holds: the document ``manifest.json``, field for field.

    Attributes
    ----------
    format, format_version
        :data:`ARCHIVE_FORMAT` and :data:`ARCHIVE_VERSION`.
    created_at : str
        ISO 8601 UTC time of the backup.
    database : DatabaseEntry
        The database copy or dump.
    counts : dict
        Rows per table at backup time (``clip``, ``model``, ``job``…), for the operator.
    files : tuple of ArchiveEntry
        Blobs and model files.
    """

    model_config = ConfigDict(frozen=True)

    format: Literal["kinemetric-backup"] = ARCHIVE_FORMAT
    format_version: Literal[1] = ARCHIVE_VERSION
    created_at: str = ""
    database: DatabaseEntry
    counts: dict[str, int] = Field(default_factory=dict)
    files: tuple[ArchiveEntry, ...] = ()

    @property
    def dialect(self) -> str:
        """``sqlite`` or ``postgresql``: the database kind the archive restores into."""
        return self.database.dialect

    @property
    def schema_revision(self) -> str | None:
        """Alembic revision of the database copy."""
        return self.database.schema_revision

    def to_json(self) -> bytes:
        """Return the manifest document, UTF-8 JSON (keys sorted, one-space indent)."""
        return (json.dumps(self.model_dump(mode="json"), indent=1, sort_keys=True) + "\n").encode()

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
        except ValueError as exc:
            raise BackupError(f"{where}: the manifest is malformed ({exc})") from exc
        if not isinstance(doc, dict):
            raise BackupError(f"{where}: the manifest is malformed (not a JSON object)")
        if doc.get("format") != ARCHIVE_FORMAT:
            raise BackupError(f"{where}: not a Kinemetric backup (format {doc.get('format')!r})")
        if doc.get("format_version") != ARCHIVE_VERSION:
            raise BackupError(
                f"{where}: backup format version {doc.get('format_version')!r} is not "
                f"supported (this version reads {ARCHIVE_VERSION})"
            )
        try:
            return cls.model_validate(doc)
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()[:3]
            )
            raise BackupError(f"{where}: the manifest is malformed ({problems})") from exc


def data_files(settings: Settings) -> Iterator[tuple[str, Path]]:
    """Yield ``(member name, path)`` of every final-named blob and model file, sorted."""
    blobs = settings.blob_dir
    if blobs.is_dir():
        for path in sorted(blobs.glob("??/*")):
            name = f"data/blobs/{path.parent.name}/{path.name}"
            if path.is_file() and BLOB_MEMBER.fullmatch(name):
                yield name, path
    models = settings.model_dir
    if models.is_dir():
        for path in sorted(models.glob("*.npz"), key=lambda p: (len(p.name), p.name)):
            name = f"data/models/{path.name}"
            if path.is_file() and MODEL_MEMBER.fullmatch(name):
                yield name, path
