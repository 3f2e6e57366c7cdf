"""``kinemetric backup OUT`` and ``kinemetric restore IN``: the archive commands of the service.

Both read ``DATABASE_URL`` and ``KINEMETRIC_DATA_DIR`` (or ``--database-url`` and
``--data-dir``) like ``kinemetric serve``. They plug into the CLI through the entry-point group
``kinemetric.commands``. Exit codes: 0 done, 1 the backup or restore failed (the message says
why), 2 the configuration is invalid.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

__all__ = ["main_backup", "main_restore", "register_backup", "register_restore"]


def _out(text: str, *, err: bool = False) -> None:
    stream = sys.stderr if err else sys.stdout
    stream.write(text + "\n")
    stream.flush()


def _add_target_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--database-url", help="SQLAlchemy URL of the database (default: DATABASE_URL)"
    )
    parser.add_argument(
        "--data-dir", type=Path, help="folder of blobs and models (default: KINEMETRIC_DATA_DIR)"
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace an existing archive (backup) or a non-empty target (restore)",
    )


def _settings(args: argparse.Namespace, command: str) -> Any:
    from service.core.settings import Settings

    overrides: dict[str, Any] = {}
    if args.database_url:
        overrides["database_url"] = args.database_url
    if args.data_dir is not None:
        overrides["data_dir"] = args.data_dir
    try:
        return Settings(**overrides)
    except ValueError as exc:
        _out(f"kinemetric {command}: invalid configuration: {exc}", err=True)
        return None


def register_backup(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kinemetric backup`` to the CLI.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``kinemetric`` subcommand table.
    """
    parser = subparsers.add_parser(
        "backup",
        help="write one archive of the database, uploads and models",
        description="Write a backup archive (tar.gz with a manifest of SHA-256 sums): the "
        "database (SQLite online backup, or pg_dump in custom format), every stored upload and "
        "every model file. Safe while the service runs. The archive appears under its name only "
        "once it is complete.",
    )
    parser.add_argument("out", type=Path, metavar="OUT", help="archive to write, e.g. kin.tar.gz")
    _add_target_options(parser)
    parser.set_defaults(func=main_backup)


def register_restore(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kinemetric restore`` to the CLI.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``kinemetric`` subcommand table.
    """
    parser = subparsers.add_parser(
        "restore",
        help="restore an archive written by `kinemetric backup`",
        description="Verify a backup archive whole, then restore it into DATABASE_URL (an empty "
        "SQLite file or an empty Postgres database that exists) and KINEMETRIC_DATA_DIR. Stop the "
        "service and workers of the target first. A target holding data is refused unless "
        "--force is given.",
    )
    parser.add_argument("archive", type=Path, metavar="IN", help="archive to restore")
    parser.add_argument(
        "--verify-only",
        action="store_true",
        help="check the archive against its manifest and exit, writing nothing",
    )
    _add_target_options(parser)
    parser.set_defaults(func=main_restore)


def main_backup(args: argparse.Namespace) -> int:
    """Run ``kinemetric backup``; return the exit code."""
    from service.ops.backup import BackupError, create_backup

    settings = _settings(args, "backup")
    if settings is None:
        return 2
    try:
        summary = create_backup(settings, args.out, force=args.force)
    except BackupError as exc:
        _out(f"kinemetric backup: {exc}", err=True)
        return 1
    m = summary.manifest
    _out(
        f"backup written to {summary.path} ({summary.size_bytes} bytes): {m.dialect} database at "
        f"revision {m.schema_revision}, {m.counts.get('clip', 0)} clips, {summary.n_blobs} "
        f"blobs, {summary.n_models} model files"
    )
    return 0


def main_restore(args: argparse.Namespace) -> int:
    """Run ``kinemetric restore``; return the exit code."""
    from service.ops.backup import BackupError, restore_backup, verify_archive

    try:
        if args.verify_only:
            m = verify_archive(args.archive)
            _out(
                f"{args.archive}: OK, {m.dialect} database, {len(m.files)} files, taken "
                f"{m.created_at}"
            )
            return 0
        settings = _settings(args, "restore")
        if settings is None:
            return 2
        summary = restore_backup(settings, args.archive, force=args.force)
    except BackupError as exc:
        _out(f"kinemetric restore: {exc}", err=True)
        return 1
    m = summary.manifest
    _out(
        f"restored {args.archive} (taken {m.created_at}, {m.counts.get('clip', 0)} clips, "
        f"{len(m.files)} files) into {summary.database_url} and {summary.data_dir}; the schema "
        f"is at revision {m.schema_revision} (`kinemetric serve` migrates SQLite to the newest)"
    )
    if summary.requeued:
        _out(
            f"  {summary.requeued} clip(s) were queued or processing without an ingest job in "
            "the archive: their ingest was queued again"
        )
    return 0
