"""Durable files: atomic writes (temp file, ``fsync``, rename, ``fsync`` of the folder), hashing.

One implementation for the blob store, the model store, backups and the admin token file. A
file is written under a temporary name in its final folder, flushed to disk, then renamed over
(or linked to) its final name, and the folder entry is made durable by an ``fsync`` of the
folder: after a crash the final name holds either the old content or the whole new one, never a
part. On any error before the rename the temporary file is removed.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

__all__ = ["AtomicFile", "fsync_dir", "sha256_file"]


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Make the entries of folder ``path`` (a rename, a new file) durable."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def sha256_file(path: str | os.PathLike[str]) -> tuple[str, int]:
    """Return the SHA-256 hex digest of the file at ``path`` and its size in bytes.

    The file is read in chunks (``hashlib.file_digest``), so memory stays flat whatever its size.
    """
    with open(path, "rb") as fh:
        digest = hashlib.file_digest(fh, "sha256")
        return digest.hexdigest(), fh.tell()


class AtomicFile:
    """A temporary file in ``folder`` that becomes a final file only by :meth:`commit`.

    Use as a context manager; ``file`` is open for binary writing. Leaving the block without a
    commit (an error, or a decision not to keep it) removes the temporary file.

    Parameters
    ----------
    folder : path
        Where the temporary file is made: the final file's folder, so the rename stays atomic.
    prefix, suffix : str
        Of the temporary file's name (a leading dot keeps it out of listings and globs).

    Examples
    --------
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> with AtomicFile(folder, prefix=".x-") as out:
    ...     _ = out.file.write(b"data")
    ...     final = out.commit(folder / "x.bin")
    >>> final.read_bytes(), [p.name for p in folder.iterdir()]
    (b'data', ['x.bin'])
    """

    def __init__(
        self, folder: str | os.PathLike[str], *, prefix: str = ".tmp-", suffix: str = ""
    ) -> None:
        fd, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=folder)
        self.path = Path(name)
        self.file: BinaryIO = os.fdopen(fd, "wb")
        self._committed = False

    def commit(
        self,
        final: str | os.PathLike[str],
        *,
        mode: int = 0o644,
        replace: bool = True,
        sync_dirs: Iterable[str | os.PathLike[str]] = (),
    ) -> Path:
        """Flush and ``fsync`` the content, give it ``mode`` and move it to ``final``.

        Parameters
        ----------
        final : path
            The final name, in the same file system as the temporary file.
        mode : int
            Permission bits of the final file.
        replace : bool
            True: rename over an existing ``final``. False: link, so an existing ``final`` is kept
            and :class:`FileExistsError` raised (the temporary file is removed on exit).
        sync_dirs : iterable of paths
            Folders to ``fsync`` besides ``final``'s own (e.g. the parent of a new folder).

        Returns
        -------
        Path
            ``final``.
        """
        final = Path(final)
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        os.chmod(self.path, mode)
        if replace:
            os.replace(self.path, final)
        else:
            os.link(self.path, final)  # FileExistsError when another writer got there first
            self.path.unlink()
        self._committed = True
        for folder in (final.parent, *sync_dirs):
            fsync_dir(folder)
        return final

    def __enter__(self) -> AtomicFile:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.file.close()
        if not self._committed:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
