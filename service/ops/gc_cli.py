"""``kinemetric gc``: remove stored files that no clip needs any more.

Reads ``DATABASE_URL`` and ``KINEMETRIC_DATA_DIR`` (or ``--database-url`` and ``--data-dir``)
like ``kinemetric serve``, and plugs into the CLI through the entry-point group
``kinemetric.commands``. Safe while the service runs (uploads and the collection share a lock,
see :mod:`service.core.blobgc`). Exit codes: 0 done, 1 the collection failed (the message
says why), 2 the configuration is invalid.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

__all__ = ["main_gc", "register_gc"]


def _out(text: str, *, err: bool = False) -> None:
    stream = sys.stderr if err else sys.stdout
    stream.write(text + "\n")
    stream.flush()


def register_gc(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kinemetric gc`` to the CLI.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``kinemetric`` subcommand table.
    """
    parser = subparsers.add_parser(
        "gc",
        help="remove stored uploads and skeletons that no clip needs",
        description="Delete every blob of the data folder that no live clip (and no running ingest "
        "job) names: files of deleted clips, and what an upload that crashed "
        "before it committed left behind. Safe while the service runs.",
    )
    parser.add_argument(
        "--database-url", help="SQLAlchemy URL of the database (default: DATABASE_URL)"
    )
    parser.add_argument(
        "--data-dir", type=Path, help="folder of blobs and models (default: KINEMETRIC_DATA_DIR)"
    )
    parser.add_argument(
        "--grace-s",
        type=float,
        default=None,
        help="keep unreferenced blobs written less than this many seconds ago "
        "(default: KINEMETRIC_BLOB_GC_GRACE_S, 3600)",
    )
    parser.set_defaults(func=main_gc)


def main_gc(args: argparse.Namespace) -> int:
    """Run ``kinemetric gc``; return the exit code."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import SQLAlchemyError

    from service.core.blobgc import collect_blobs
    from service.core.blobstore import BlobStore
    from service.core.db.engine import make_engine, make_session_factory
    from service.core.db.migrate import is_up_to_date
    from service.core.settings import Settings

    overrides: dict[str, Any] = {}
    if args.database_url:
        overrides["database_url"] = args.database_url
    if args.data_dir is not None:
        overrides["data_dir"] = args.data_dir
    try:
        settings = Settings(**overrides)
    except ValueError as exc:
        _out(f"kinemetric gc: invalid configuration: {exc}", err=True)
        return 2
    if args.grace_s is not None and not args.grace_s >= 0:
        _out(f"kinemetric gc: --grace-s must be 0 or more, got {args.grace_s}", err=True)
        return 2
    grace = settings.blob_gc_grace_s if args.grace_s is None else args.grace_s
    if not settings.blob_dir.is_dir():
        _out(f"kinemetric gc: no blob folder at {settings.blob_dir}: check --data-dir", err=True)
        return 1
    if settings.is_sqlite:
        db_file = make_url(settings.database_url).database
        if not db_file or not Path(db_file).is_file():  # connecting would create it empty
            _out(f"kinemetric gc: no SQLite database at {db_file}: check DATABASE_URL", err=True)
            return 1
    engine = make_engine(settings.database_url)
    try:
        if not is_up_to_date(settings.database_url):
            _out(
                "kinemetric gc: the database schema is not at the newest migration: run "
                "`kinemetric serve` (or `alembic upgrade head`) first",
                err=True,
            )
            return 1
        with make_session_factory(engine)() as session:
            result = collect_blobs(session, BlobStore(settings.blob_dir), grace_s=grace)
    except (SQLAlchemyError, OSError) as exc:
        _out(f"kinemetric gc: {type(exc).__name__}: {exc}", err=True)
        return 1
    finally:
        engine.dispose()
    _out(
        f"blob collection: {result.n_deleted} of {result.n_checked} blobs removed "
        f"({result.bytes_freed} bytes freed), {result.n_kept_young} unreferenced kept "
        f"(younger than {grace:g} s)"
    )
    return 0
