"""Collection of blobs that no clip needs any more, and the lock it shares with uploads.

Blobs are content-addressed and shared: two clips with the same ASF skeleton name one skeleton
blob, and a deleted clip's bytes may be uploaded again. A blob is *referenced* while a live
clip names it (``sha256`` or ``skeleton_sha256``), or a deleted clip whose ingest job is still
``running`` (:meth:`~service.core.db.repositories.ClipRepository.referenced_blobs`);
:func:`collect_blobs` removes the others.

The race to close is "an upload stores (or finds) a blob, then commits a clip naming it" against
"the collector finds the blob unreferenced and deletes it". Both sides follow one discipline:

- the collector reads the references and deletes files inside one write transaction holding
  the blob lock exclusively (:func:`lock_blobs`);
- an upload, inside the write transaction that inserts its clips, takes the blob lock shared,
  then checks that every blob its clips name is on disk and stores again any that is missing
  (:func:`ensure_blobs`; the bytes are still in memory), and only then commits.

On Postgres the lock is a transaction-scoped advisory lock (uploads share it, the collector
waits for them and they wait for it); on SQLite the write transaction (``BEGIN IMMEDIATE``)
already serialises every writer, so it is the lock. Either way a collector that deleted a blob
finished before the upload checked for it, and an upload that committed a reference did so
before the collector read the references.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
import time
from collections.abc import Collection, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import text
from sqlalchemy.orm import Session

from service.core.blobstore import BlobStore
from service.core.db.queue import begin_write
from service.core.db.repositories import ClipRepository

__all__ = [
    "BACKUP_MARKER_MAX_AGE_S",
    "BLOB_LOCK_KEY",
    "BlobCollection",
    "backup_running",
    "backups_running",
    "collect_blobs",
    "ensure_blobs",
    "lock_blobs",
]

log = logging.getLogger(__name__)

#: Postgres advisory lock key of the blob store ("knm-blob" in ASCII, a signed 64-bit value).
BLOB_LOCK_KEY = 0x6B6E6D2D626C6F62
_LOCK_EXCLUSIVE = text("SELECT pg_advisory_xact_lock(:key)")
_LOCK_SHARED = text("SELECT pg_advisory_xact_lock_shared(:key)")


def lock_blobs(session: Session, *, exclusive: bool) -> None:
    """Take the blob lock for the rest of the caller's write transaction.

    Parameters
    ----------
    session : Session
        A session inside :func:`~service.core.db.queue.begin_write` (on SQLite that transaction
        holds the database's write lock, which is the blob lock).
    exclusive : bool
        True for the collector, False for an upload (uploads do not wait for each other).
    """
    if session.get_bind().dialect.name != "postgresql":
        return
    stmt = _LOCK_EXCLUSIVE if exclusive else _LOCK_SHARED
    session.execute(stmt, {"key": BLOB_LOCK_KEY})


def ensure_blobs(blobs: BlobStore, contents: Mapping[str, bytes]) -> int:
    """Store again any of ``contents`` that is missing (a collector removed it meanwhile).

    Call it after :func:`lock_blobs` ``(exclusive=False)``, in the transaction that commits the
    references.

    Parameters
    ----------
    blobs : BlobStore
        The store.
    contents : mapping of str to bytes
        The bytes of every blob the transaction's clips name, by hash.

    Returns
    -------
    int
        How many had to be stored again.
    """
    restored = 0
    for sha256, data in contents.items():
        if not blobs.exists(sha256):
            stored, _ = blobs.put_bytes(data)
            if stored != sha256:  # the caller's hash and bytes disagree: a programming error
                raise ValueError(f"blob content hashes to {stored}, not {sha256}")
            restored += 1
    if restored:
        log.info("stored %d blob(s) again that the collector had removed meanwhile", restored)
    return restored


@dataclass(frozen=True)
class BlobCollection:
    """What one :func:`collect_blobs` run did.

    Attributes
    ----------
    n_checked : int
        Blobs looked at.
    n_deleted : int
        Blobs removed (no clip needed them).
    bytes_freed : int
        Their total size in bytes.
    n_kept_young : int
        Unreferenced blobs kept because they were written less than ``grace_s`` ago.
    """

    n_checked: int
    n_deleted: int
    bytes_freed: int
    n_kept_young: int

    def to_dict(self) -> dict[str, int]:
        """Return the counts as a JSON-ready dict."""
        return {
            "checked": self.n_checked,
            "deleted": self.n_deleted,
            "bytes_freed": self.bytes_freed,
            "kept_young": self.n_kept_young,
        }


#: A backup marker older than this (seconds) is from a backup that died: it no longer defers.
BACKUP_MARKER_MAX_AGE_S = 24 * 3600
_BACKUP_MARKER = ".backup-running-"


@contextlib.contextmanager
def backup_running(blobs: BlobStore) -> Iterator[Path]:
    """Mark the blob store as being backed up for the duration of the ``with`` block.

    A backup copies the database first and the blob files after; a blob deleted in between
    would be missing from the archive although its database names it. While a marker exists
    (and is younger than :data:`BACKUP_MARKER_MAX_AGE_S`), :func:`collect_blobs` deletes nothing.

    Parameters
    ----------
    blobs : BlobStore
        The store being backed up.

    Yields
    ------
    Path
        The marker file (removed on exit, also after an error).
    """
    fd, name = tempfile.mkstemp(prefix=_BACKUP_MARKER, dir=blobs.root)
    os.close(fd)
    marker = Path(name)
    try:
        yield marker
    finally:
        with contextlib.suppress(FileNotFoundError):
            marker.unlink()


def backups_running(blobs: BlobStore, *, now_s: float | None = None) -> list[str]:
    """Names of the live backup markers of the store (see :func:`backup_running`)."""
    now_s = time.time() if now_s is None else now_s
    live = []
    for path in blobs.root.glob(_BACKUP_MARKER + "*"):
        try:
            age = now_s - path.stat().st_mtime
        except FileNotFoundError:
            continue
        if age < BACKUP_MARKER_MAX_AGE_S:
            live.append(path.name)
    return sorted(live)


def collect_blobs(
    session: Session,
    blobs: BlobStore,
    *,
    only: Collection[str] | None = None,
    grace_s: float = 0.0,
    now_s: float | None = None,
) -> BlobCollection:
    """Delete the blobs that no clip references (see the module docstring for the lock).

    Parameters
    ----------
    session : Session
        A session with no transaction in progress (the collection opens its own).
    blobs : BlobStore
        The store.
    only : collection of str, optional
        Look only at these hashes (the blobs of a clip just deleted, of a refused upload);
        every blob in the store when left out.
    grace_s : float
        Keep unreferenced blobs written less than this many seconds ago (an upload may still
        be storing its files: it would store them again, see :func:`ensure_blobs`).
    now_s : float, optional
        Current time in seconds since the epoch (tests pass one).

    Returns
    -------
    BlobCollection
        Counts of what was checked and removed.
    """
    now_s = time.time() if now_s is None else now_s
    running = backups_running(blobs, now_s=now_s)
    if running:  # the backup copies the files its database snapshot names: delete none now
        log.info("blob collection deferred: a backup is running (%s)", ", ".join(running))
        return BlobCollection(n_checked=0, n_deleted=0, bytes_freed=0, n_kept_young=0)
    if only is None:
        found = list(blobs.iter_blobs())
    else:
        found = []
        for sha256 in sorted(set(only)):
            path = blobs.path(sha256)
            try:
                stat = path.stat()
            except FileNotFoundError:
                continue
            found.append((sha256, stat.st_size, stat.st_mtime))
    n_young = n_deleted = freed = 0
    if found:
        with begin_write(session):
            lock_blobs(session, exclusive=True)
            referenced = ClipRepository(session).referenced_blobs(
                None if only is None else [sha for sha, _, _ in found]
            )
            for sha256, size, mtime in found:
                if sha256 in referenced:
                    continue
                if now_s - mtime < grace_s:
                    n_young += 1
                elif blobs.delete(sha256):
                    n_deleted += 1
                    freed += size
    result = BlobCollection(
        n_checked=len(found), n_deleted=n_deleted, bytes_freed=freed, n_kept_young=n_young
    )
    if n_deleted:
        log.info("blob collection: removed %d blob(s), %d bytes", n_deleted, freed)
    return result
