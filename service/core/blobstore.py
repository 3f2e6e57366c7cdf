"""Content-addressed store of uploaded files: ``<root>/<sha256[:2]>/<sha256>``.

A blob is written to a temporary file in the store's folder while it is hashed, flushed with
``fsync``, renamed to its final name and the folder entry made durable with an ``fsync`` of the
folder. A reader therefore sees either no blob or all of it, whatever happens midway; a stream
that fails or exceeds its limit leaves nothing behind.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

from service.core.fsutil import AtomicFile

__all__ = ["BlobNotFound", "BlobStore", "BlobTooLarge", "DEFAULT_CHUNK_BYTES", "remove_old_files"]

DEFAULT_CHUNK_BYTES = 1 << 20
_SHA256 = re.compile(r"[0-9a-f]{64}")
_TMP_PREFIX = ".incoming-"


class BlobTooLarge(ValueError):
    """A stream went over the byte limit while it was being stored (nothing was kept).

    Parameters
    ----------
    limit : int
        The limit in bytes.
    received : int
        Bytes read when the limit was crossed (more than ``limit``).
    """

    def __init__(self, limit: int, received: int) -> None:
        super().__init__(f"upload exceeds the limit of {limit} bytes (read {received} so far)")
        self.limit, self.received = limit, received


class BlobNotFound(FileNotFoundError):
    """No blob of that hash is stored."""


class BlobStore:
    """Content-addressed files under ``root``.

    Parameters
    ----------
    root : str or Path
        Folder of the store (``$KINEMETRIC_DATA_DIR/blobs``); created when missing.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, sha256: str) -> Path:
        """Return where the blob of ``sha256`` lives (whether or not it exists).

        Raises
        ------
        ValueError
            When ``sha256`` is not 64 lowercase hex digits (so no path can escape the store).
        """
        if not isinstance(sha256, str) or not _SHA256.fullmatch(sha256):
            raise ValueError(f"not a sha256 hex digest: {sha256!r}")
        return self.root / sha256[:2] / sha256

    def exists(self, sha256: str) -> bool:
        """Whether the blob of ``sha256`` is stored."""
        return self.path(sha256).is_file()

    def put_stream(
        self, chunks: Iterable[bytes], *, max_bytes: int | None = None
    ) -> tuple[str, int]:
        """Store the concatenation of ``chunks`` and return its hash and size.

        Parameters
        ----------
        chunks : iterable of bytes
            The content, in order; consumed once.
        max_bytes : int, optional
            Largest size accepted. Reading stops at the first chunk that crosses it.

        Returns
        -------
        sha256 : str
            Hex digest of the content: the blob's name.
        size : int
            Bytes stored.

        Raises
        ------
        BlobTooLarge
            When the content exceeds ``max_bytes``; the temporary file is removed.
        Exception
            Whatever the iterable raises, after the temporary file is removed.
        """
        digest = hashlib.sha256()
        size = 0
        with AtomicFile(self.root, prefix=_TMP_PREFIX) as tmp:
            for chunk in chunks:
                size += len(chunk)
                if max_bytes is not None and size > max_bytes:
                    raise BlobTooLarge(max_bytes, size)
                digest.update(chunk)
                tmp.file.write(chunk)
            sha256 = digest.hexdigest()
            final = self.path(sha256)
            if final.is_file():
                return sha256, size  # same content already stored: the temporary file goes
            final.parent.mkdir(exist_ok=True)
            tmp.commit(final, mode=0o644, sync_dirs=(self.root,))
        return sha256, size

    def put_bytes(self, data: bytes, *, max_bytes: int | None = None) -> tuple[str, int]:
        """Store ``data``; see :meth:`put_stream`."""
        return self.put_stream([bytes(data)], max_bytes=max_bytes)

    def put_file(
        self,
        fileobj: BinaryIO,
        *,
        max_bytes: int | None = None,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    ) -> tuple[str, int]:
        """Store what is left to read of a binary file object; see :meth:`put_stream`."""
        return self.put_stream(_iter_file(fileobj, chunk_bytes), max_bytes=max_bytes)

    def open(self, sha256: str) -> BinaryIO:
        """Open the blob of ``sha256`` for reading (binary).

        Raises
        ------
        BlobNotFound
            When it is not stored.
        """
        try:
            return self.path(sha256).open("rb")
        except FileNotFoundError:
            raise BlobNotFound(f"no blob {sha256}") from None

    def read_bytes(self, sha256: str) -> bytes:
        """Return the content of the blob of ``sha256``.

        Raises
        ------
        BlobNotFound
            When it is not stored.
        """
        with self.open(sha256) as fh:
            return fh.read()

    def delete(self, sha256: str) -> bool:
        """Remove the blob of ``sha256``; return whether it existed."""
        try:
            self.path(sha256).unlink()
        except FileNotFoundError:
            return False
        return True

    def iter_blobs(self) -> Iterator[tuple[str, int, float]]:
        """Yield every final-named blob of the store (temporaries and stray names are skipped).

        Yields
        ------
        sha256 : str
            The blob's name (its content hash).
        size : int
            Its size in bytes.
        mtime : float
            When it was last written, in seconds since the epoch.
        """
        for path in sorted(self.root.glob("??/*")):
            name = path.name
            if path.parent.name != name[:2] or not _SHA256.fullmatch(name):
                continue
            try:
                info = path.stat()
            except FileNotFoundError:  # removed meanwhile
                continue
            yield name, info.st_size, info.st_mtime

    def remove_stale_temporaries(
        self, older_than_s: float | None = None, *, now: float | None = None
    ) -> int:
        """Remove temporary files left by a killed process; return how many were removed.

        Parameters
        ----------
        older_than_s : float, optional
            Remove only temporaries last modified more than this many seconds ago, so that a
            write in progress in another process (another API replica) is left alone. Without
            it every temporary goes: call it so only while no process writes.
        now : float, optional
            The current time as a Unix timestamp (tests pass their own); default the clock.

        Returns
        -------
        int
            Temporaries removed.
        """
        return remove_old_files(self.root.glob(_TMP_PREFIX + "*"), older_than_s, now=now)


def remove_old_files(
    paths: Iterable[Path], older_than_s: float | None, *, now: float | None = None
) -> int:
    """Remove the regular files among ``paths`` not modified for ``older_than_s`` seconds.

    Parameters
    ----------
    paths : iterable of Path
        Candidates (a glob of a store's temporary names).
    older_than_s : float or None
        Minimum age in seconds, by modification time; None removes every candidate.
    now : float, optional
        The current time as a Unix timestamp; default the clock.

    Returns
    -------
    int
        Files removed (one that vanished meanwhile, or is not a regular file, is skipped).
    """
    cutoff = None if older_than_s is None else (time.time() if now is None else now) - older_than_s
    removed = 0
    for path in paths:
        try:
            info = path.lstat()
            if not stat.S_ISREG(info.st_mode):
                continue
            if cutoff is not None and info.st_mtime > cutoff:
                continue  # young: maybe another process's write in progress
            path.unlink()
        except FileNotFoundError:
            continue
        removed += 1
    return removed


def _iter_file(fileobj: BinaryIO, chunk_bytes: int) -> Iterator[bytes]:
    while chunk := fileobj.read(chunk_bytes):
        yield chunk
