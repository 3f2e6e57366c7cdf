"""Reading a backup archive: its manifest, and every member checked against it."""

from __future__ import annotations

import contextlib
import hashlib
import os
import tarfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from service.backup.manifest import (
    BLOB_MEMBER,
    CHUNK_BYTES,
    MANIFEST_NAME,
    MODEL_MEMBER,
    PGDUMP_MEMBER,
    SQLITE_MEMBER,
    ArchiveEntry,
    BackupError,
    Manifest,
)

__all__ = ["open_archive", "read_manifest", "verify_archive"]


def read_manifest(archive: str | os.PathLike[str]) -> Manifest:
    """Return the manifest of an archive (without checking the other members).

    Raises
    ------
    BackupError
        When the file is missing, not a tar archive, or has no valid manifest.
    """
    archive = Path(archive)
    with open_archive(archive) as tar:
        return _manifest_of(tar, archive)


@contextlib.contextmanager
def open_archive(archive: Path) -> Iterator[tarfile.TarFile]:
    """Open a backup archive for reading; read errors inside become :class:`BackupError`."""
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
    with open_archive(archive) as tar:
        manifest = _manifest_of(tar, archive)
        expected = {e.path: e for e in (manifest.database, *manifest.files)}
        if manifest.database.path not in (SQLITE_MEMBER, PGDUMP_MEMBER):
            raise BackupError(f"{archive}: unexpected database member {manifest.database.path!r}")
        for entry in manifest.files:
            blob = BLOB_MEMBER.fullmatch(entry.path)
            if blob is None and MODEL_MEMBER.fullmatch(entry.path) is None:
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
        while chunk := fh.read(CHUNK_BYTES):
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
