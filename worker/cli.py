"""``kinemetric worker`` (also ``python -m worker``): run the job loop in this process.

SIGTERM or SIGINT asks the worker to stop: the current job finishes, or, when it is a training
that checks for interruption between steps, goes back to the queue unfinished; then the process
exits 0. A second signal ends the process at once (the job's lease then expires and another
worker takes it over).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType

__all__ = ["add_arguments", "main", "register", "run"]

log = logging.getLogger(__name__)

_DESCRIPTION = (
    "Run the background job worker (ingest, train) against DATABASE_URL. SIGTERM or SIGINT "
    "stops it: the current job finishes, or goes back to the queue when it is a training."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the worker's options to ``parser``."""
    parser.add_argument(
        "--worker-id", help="id written into claimed jobs (default host:pid:random)"
    )
    parser.add_argument(
        "--poll-s",
        type=float,
        help="seconds to wait when the queue is empty (KINEMETRIC_WORKER_POLL_S)",
    )
    parser.add_argument(
        "--kinds",
        help="comma-separated job kinds this worker takes, e.g. 'ingest' or 'train' "
        "(KINEMETRIC_WORKER_KINDS; default every kind)",
    )
    parser.add_argument("--once", action="store_true", help="run the jobs that are due, then exit")
    parser.add_argument(
        "--migrate",
        action="store_true",
        help="upgrade the database schema to the newest migration before starting",
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``worker`` subcommand (entry point of the ``kinemetric.commands`` group)."""
    parser = subparsers.add_parser(
        "worker",
        help="run the background job worker (ingest, train)",
        description=_DESCRIPTION,
    )
    add_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the worker with parsed arguments; return the exit code."""
    from service.db import migrate
    from service.settings import Settings
    from worker.loop import Worker

    try:
        settings = Settings()
    except ValueError as exc:  # pydantic's ValidationError names each setting and its value
        log.error("invalid configuration: %s", exc)
        return 2
    if args.poll_s is not None:
        settings = settings.model_copy(update={"worker_poll_s": args.poll_s})
    kinds = _kinds(args.kinds, settings.worker_kinds)
    if isinstance(kinds, str):
        log.error("%s", kinds)
        return 2
    if args.migrate:
        migrate.upgrade(settings.database_url)
    current, head = migrate.current_revision(settings.database_url), migrate.head_revision()
    if current != head:
        log.error(
            "the database schema is at revision %s, the worker needs %s: run "
            "`kinemetric worker --migrate` or `kinemetric serve`, which upgrade it",
            current or "none (empty database)",
            head,
        )
        return 2

    from service.db.engine import make_engine
    from service.installation import InstallationMismatch, bind_installation

    engine = make_engine(settings.database_url)
    try:
        bind_installation(settings, engine)
    except InstallationMismatch as exc:
        log.error("%s", exc)
        return 2
    finally:
        engine.dispose()

    worker = Worker(settings, worker_id=args.worker_id, kinds=kinds)
    if kinds is not None:
        log.info("worker %s takes %s jobs only", worker.worker_id, ", ".join(kinds))
    if args.once:
        try:
            while worker.run_once():
                pass
        finally:
            worker.close()
        return 0

    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        log.warning("%s: stopping; the current job finishes or goes back to the queue", name)
        stop.set()
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second signal ends the process
        signal.signal(signal.SIGINT, signal.default_int_handler)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        worker.run(stop)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    return 0


def _kinds(option: str | None, setting: tuple[str, ...]) -> tuple[str, ...] | None | str:
    """Return the kinds a worker takes (None: every kind), or a message naming a bad one."""
    from service.db.models import JOB_KINDS

    if option is not None:
        kinds = tuple(k.strip() for k in option.split(",") if k.strip())
        where = "--kinds"
    else:
        kinds, where = setting, "KINEMETRIC_WORKER_KINDS"
    if not kinds:
        return None
    unknown = [k for k in kinds if k not in JOB_KINDS]
    if unknown:
        return (
            f"{where}: unknown job kind(s) {', '.join(map(repr, unknown))}; the kinds are "
            f"{', '.join(JOB_KINDS)}"
        )
    return kinds


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m worker``."""
    parser = argparse.ArgumentParser(prog="python -m worker", description=_DESCRIPTION)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    add_arguments(parser)
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
