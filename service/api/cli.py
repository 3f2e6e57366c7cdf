"""``kinemetric serve`` and ``kinemetric import``: the service's subcommands of the CLI.

They plug into ``kinemetric`` through the entry-point group ``kinemetric.commands`` (see
:mod:`kinemetric.cli`), so the library never imports the service.

``serve`` runs the API (and, with SQLite, the job worker) in one process. ``import`` uploads a
folder or a manifest of clips to a running server over HTTP; it is resumable, because clips the
server already holds (same SHA-256) are skipped.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from kinemetric.client import (
    MOTION_EXTENSIONS,
    Client,
    ClientError,
    ImportItem,
    ImportSummary,
    collect_items,
)
from kinemetric.commands.common import positive_int
from kinemetric.commands.remote import (
    add_connection_args,
    follow_job,
    report_training,
    resolve_admin_token,
)

__all__ = [
    "MOTION_EXTENSIONS",
    "ImportItem",
    "ImportSummary",
    "collect_items",
    "import_items",
    "main_import",
    "main_serve",
    "register_import",
    "register_serve",
]

log = logging.getLogger(__name__)


def _out(text: str = "", *, err: bool = False) -> None:
    stream = sys.stderr if err else sys.stdout
    stream.write(text + "\n")
    stream.flush()


# --------------------------------------------------------------------------------------- serve
def register_serve(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kinemetric serve`` to the CLI.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``kinemetric`` subcommand table.
    """
    parser = subparsers.add_parser(
        "serve",
        help="run the HTTP API (and the embedded job worker with SQLite)",
        description="Run the Kinemetric API. With the embedded SQLite database it migrates the "
        "schema first and runs the job worker in the same process; with Postgres the schema "
        "must already be current (run the migrations).",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    parser.add_argument(
        "--log-level",
        default="info",
        choices=("critical", "error", "warning", "info", "debug"),
        help="uvicorn log level",
    )
    parser.set_defaults(func=main_serve)


def _prepare_database(settings: Any) -> str | None:
    """Migrate the embedded SQLite database; check a server database is current.

    Returns
    -------
    str or None
        Why the service cannot start, or None.
    """
    from sqlalchemy.engine import make_url

    from service.core.db.migrate import current_revision, head_revision, upgrade

    if settings.is_sqlite:
        database = make_url(settings.database_url).database
        if database and database != ":memory:":
            Path(database).expanduser().parent.mkdir(parents=True, exist_ok=True)
        upgrade(settings.database_url)
        return None
    try:
        current = current_revision(settings.database_url)
    except Exception as exc:  # unreachable server, bad credentials...
        return f"cannot reach the database: {type(exc).__name__}: {exc}"
    head = head_revision()
    if current != head:
        return (
            f"the database schema is at revision {current or 'none'} but this version needs "
            f"{head}; run the migrations first (the 'migrate' service of docker-compose.yml, or "
            "python -c 'from service.core.db.migrate import upgrade; "
            "from service.core.settings import Settings; upgrade(Settings().database_url)')"
        )
    return None


def _port_problem(host: str, port: int) -> str | None:
    """Say why ``host:port`` cannot be bound (busy, or not an address here), or None.

    Checked before anything is printed, so that a busy port is one clear message rather than
    the banner followed by uvicorn's ``[Errno 98]``.
    """
    import errno
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        return f"cannot bind to {host!r}: {exc.strerror} (give --host an address of this machine)"
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does
        try:
            sock.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return (
                    f"port {port} on {host} is already in use (another kinemetric serve?); "
                    f"stop it, or pick another port: kinemetric serve --port {port + 1} "
                    f"(make serve PORT={port + 1})"
                )
            return f"cannot bind to {host}:{port}: {exc.strerror}"
    return None


def main_serve(args: argparse.Namespace) -> int:
    """Run ``kinemetric serve``; return the exit code."""
    import uvicorn

    from service.api.app import create_app
    from service.core.installation import InstallationMismatch
    from service.core.settings import Settings, ensure_admin_token

    busy = _port_problem(args.host, args.port)
    if busy:
        _out(f"kinemetric serve: {busy}", err=True)
        return 2
    try:
        settings = Settings()
    except ValueError as exc:
        _out(f"kinemetric serve: invalid configuration: {exc}", err=True)
        return 2
    problem = _prepare_database(settings)
    if problem:
        _out(f"kinemetric serve: {problem}", err=True)
        return 2
    _token, token_path = ensure_admin_token(settings)
    try:
        app = create_app(settings)
    except InstallationMismatch as exc:
        _out(f"kinemetric serve: {exc}", err=True)
        return 2
    base = f"http://{args.host}:{args.port}"
    _out(f"Kinemetric API on {base}")
    _out(f"  interactive docs: {base}/docs")
    _out(f"  web UI:           {base}/ui/")
    if token_path is not None:
        _out(f"  admin token:      in {token_path} (send it as 'Authorization: Bearer <token>')")
    else:
        _out("  admin token:      the value of KINEMETRIC_ADMIN_TOKEN")
    worker = "embedded (same process)" if settings.embedded_worker else "off (run workers apart)"
    _out(f"  job worker:       {worker}")
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level)
    return 0


# -------------------------------------------------------------------------------------- import
def register_import(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kinemetric import`` to the CLI.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``kinemetric`` subcommand table.
    """
    parser = subparsers.add_parser(
        "import",
        help="upload a folder, a file or a manifest of clips to a running server",
        description="Upload clips to a Kinemetric server. SOURCE is a folder (every .bvh, .amc, "
        ".c3d, .npz and .json file below it; an AMC takes the only .asf of its folder, else the "
        ".asf whose name begins the AMC's, as HDM_bd.asf for HDM_bd_*.amc), one motion file, "
        "or a CSV manifest with columns path, label and skeleton (paths relative to the "
        "manifest). "
        "Clips the server already holds (same SHA-256) are skipped, so an interrupted import "
        "can simply be run again. The server is checked first (GET /healthz), and the import "
        "stops after a few files in a row find it unreachable.",
    )
    parser.add_argument("source", type=Path, metavar="DIR|FILE|MANIFEST")
    add_connection_args(parser, admin=True)
    parser.add_argument("--label", help="label every clip (a folder import has no labels)")
    parser.add_argument(
        "--label-from-folder",
        action="store_true",
        help="folder import: use each file's parent folder name as its label",
    )
    parser.add_argument("--jobs", type=positive_int, default=4, help="parallel uploads (default 4)")
    parser.add_argument(
        "--wait",
        action="store_true",
        help="wait until the server has ingested every clip (and, with --retrain, trained)",
    )
    parser.add_argument(
        "--retrain",
        action="store_true",
        help="queue a training job afterwards (admin token: --token, $KINEMETRIC_ADMIN_TOKEN "
        "or the server's admin_token file)",
    )
    parser.add_argument(
        "--activate",
        choices=("auto", "always", "never"),
        default="auto",
        help="with --retrain: when the new model becomes active (default auto)",
    )
    parser.add_argument(
        "--max-connection-errors",
        type=positive_int,
        default=3,
        help="stop after this many files in a row find the server unreachable (default 3)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=main_import)


def import_items(
    items: Iterable[ImportItem],
    *,
    url: str,
    api_key: str | None = None,
    token: str | None = None,
    jobs: int = 4,
    wait: bool = False,
    timeout_s: float = 120.0,
    progress: bool = True,
    client: Any = None,
    max_connection_errors: int = 3,
) -> ImportSummary:
    """Upload items to a server, skipping what it already holds.

    A thin wrapper of :meth:`kinemetric.client.Client.import_items` with tqdm progress bars.

    Parameters
    ----------
    items : iterable of ImportItem
        From :func:`collect_items`.
    url : str
        Server base URL.
    api_key, token : str, optional
        ``X-API-Key`` and the admin bearer token.
    jobs : int
        Parallel uploads.
    wait : bool
        Wait until every clip is ingested and report ingestion failures.
    timeout_s : float
        Timeout of each request, seconds.
    progress : bool
        Show tqdm progress bars (on stderr).
    client : httpx.Client, optional
        A transport to use instead of one built from ``url`` (tests pass a ``TestClient``).
    max_connection_errors : int
        Consecutive unreachable-server failures that stop the import.

    Returns
    -------
    ImportSummary
        Counts and failures.
    """
    from tqdm import tqdm

    items = list(items)
    with Client(url, api_key=api_key, admin_token=token, timeout_s=timeout_s, http=client) as km:
        with tqdm(total=len(items), desc="uploading", unit="clip", disable=not progress) as bar:
            summary = km.import_items(
                items,
                jobs=jobs,
                max_connection_errors=max_connection_errors,
                progress=lambda _item, _outcome: bar.update(1),
            )
        if wait and summary.clip_ids and summary.aborted is None:
            _wait_for_ingest(km, summary, progress=progress)
    return summary


def _wait_for_ingest(km: Client, summary: ImportSummary, *, progress: bool) -> None:
    from tqdm import tqdm

    with tqdm(
        total=len(set(summary.clip_ids)), desc="ingesting", unit="clip", disable=not progress
    ) as bar:

        def show(done: int, _total: int) -> None:
            bar.n = done
            bar.refresh()

        final = km.wait_for_clips(summary.clip_ids, progress=show)
    for cid, clip in final.items():
        if clip["status"] == "failed":
            summary.ingest_failed.append((f"{cid} ({clip['name']})", clip.get("error") or ""))


def main_import(args: argparse.Namespace) -> int:
    """Run ``kinemetric import``; return 0 when every clip made it, 1 otherwise, 2 on bad use.

    The server is checked first (``GET /healthz``): nothing answering, or something that is not
    a Kinemetric server (a 404), is one message and exit 2 before any file is read.
    """
    token = resolve_admin_token(args.token)
    if args.retrain and not token:
        _out(
            "kinemetric import: --retrain needs the admin token: pass --token, set "
            "KINEMETRIC_ADMIN_TOKEN, or run where the server's data folder is",
            err=True,
        )
        return 2
    try:
        items = collect_items(
            args.source, label=args.label, label_from_folder=args.label_from_folder
        )
    except (OSError, ValueError) as exc:
        _out(f"kinemetric import: {exc}", err=True)
        return 2
    if not items:
        _out(f"kinemetric import: no motion files found in {args.source}", err=True)
        return 2
    with Client(args.url, api_key=args.api_key, admin_token=token, timeout_s=args.timeout) as km:
        try:
            health = km.health()
        except ClientError as exc:
            _out(f"kinemetric import: {exc.detail}", err=True)
            return 2
        version = health.get("version")
        _out(f"server {args.url} is up" + (f" (kinemetric {version})" if version else ""))
    summary = import_items(
        items,
        url=args.url,
        api_key=args.api_key,
        token=token,
        jobs=args.jobs,
        wait=args.wait,
        timeout_s=args.timeout,
        progress=not args.no_progress,
        max_connection_errors=args.max_connection_errors,
    )
    _print_summary(len(items), summary, wait=args.wait)
    if summary.aborted is not None:
        return 1
    if args.retrain:
        with Client(
            args.url, api_key=args.api_key, admin_token=token, timeout_s=args.timeout
        ) as km:
            try:
                job = km.retrain(activate=args.activate)
            except ClientError as exc:
                _out(f"retrain refused: {exc}", err=True)
                return 1
            _out(f"training queued: job {job['job_id']}, model version {job['model_version']}")
            if args.wait:
                try:
                    ended = follow_job(km, job["job_id"], bar=not args.no_progress)
                    if report_training(km, ended) != 0:
                        return 1
                except (ClientError, TimeoutError) as exc:
                    _out(f"kinemetric import: while waiting for the training: {exc}", err=True)
                    return 1
    return 0 if summary.ok else 1


def _print_summary(n_items: int, summary: ImportSummary, *, wait: bool) -> None:
    """Print the counts, the failures grouped by reason, then each failure."""
    _out(
        f"{n_items} files: {summary.uploaded} uploaded, {summary.skipped} already on the "
        f"server ({summary.relabeled} relabeled), {len(summary.failed)} failed"
        + (f", {summary.not_tried} not tried" if summary.not_tried else "")
    )
    if summary.aborted is not None:
        _out(f"import stopped: {summary.aborted}", err=True)
        return
    for path, reason in summary.failed:
        _out(f"  FAILED {path}: {reason}")
    if summary.failed:
        counts = ", ".join(f"{n} x {reason}" for reason, n in summary.failure_counts().items())
        _out(f"failures by reason: {counts}")
    if wait:
        _out(f"ingestion: {len(summary.ingest_failed)} clips failed")
        for clip, reason in summary.ingest_failed:
            _out(f"  FAILED {clip}: {reason}")
