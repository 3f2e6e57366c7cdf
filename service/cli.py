"""``kinemetric serve`` and ``kinemetric import``: the service's subcommands of the CLI.

They plug into ``kinemetric`` through the entry-point group ``kinemetric.commands`` (see
:mod:`kinemetric.cli`), so the library never imports the service.

``serve`` runs the API (and, with SQLite, the job worker) in one process. ``import`` uploads a
folder or a manifest of clips to a running server over HTTP; it is resumable, because clips the
server already holds (same SHA-256) are skipped.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import logging
import sys
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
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

MOTION_EXTENSIONS = (".bvh", ".amc", ".c3d", ".npz", ".json")
_RETRY_STATUSES = {429, 502, 503, 504}
_ATTEMPTS = 4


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

    from service.db.migrate import current_revision, head_revision, upgrade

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
            "python -c 'from service.db.migrate import upgrade; from service.settings import "
            "Settings; upgrade(Settings().database_url)')"
        )
    return None


def main_serve(args: argparse.Namespace) -> int:
    """Run ``kinemetric serve``; return the exit code."""
    import uvicorn

    from service.app import create_app
    from service.installation import InstallationMismatch
    from service.settings import Settings, ensure_admin_token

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
        help="upload a folder or a manifest of clips to a running server",
        description="Upload clips to a Kinemetric server. SOURCE is a folder (every .bvh, .amc, "
        ".c3d, .npz and .json file below it; an AMC takes the only .asf of its folder, else the "
        ".asf whose name begins the AMC's, as HDM_bd.asf for HDM_bd_*.amc) or a CSV "
        "manifest with columns path, label and skeleton (paths relative to the manifest). "
        "Clips the server already holds (same SHA-256) are skipped, so an interrupted import "
        "can simply be run again.",
    )
    parser.add_argument("source", type=Path, metavar="DIR|MANIFEST")
    parser.add_argument("--url", required=True, help="server base URL, e.g. http://127.0.0.1:8000")
    parser.add_argument("--api-key", help="X-API-Key, when the server requires one")
    parser.add_argument("--token", help="admin token; needed with --retrain")
    parser.add_argument("--label", help="label every clip (a folder import has no labels)")
    parser.add_argument(
        "--label-from-folder",
        action="store_true",
        help="folder import: use each file's parent folder name as its label",
    )
    parser.add_argument("--jobs", type=int, default=4, help="parallel uploads (default 4)")
    parser.add_argument(
        "--wait", action="store_true", help="wait until the server has ingested every clip"
    )
    parser.add_argument(
        "--retrain", action="store_true", help="queue a training job afterwards (needs --token)"
    )
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds per request")
    parser.set_defaults(func=main_import)


@dataclass(frozen=True)
class ImportItem:
    """One clip to upload: its file, optional ASF skeleton and label."""

    path: Path
    label: str | None = None
    skeleton: Path | None = None


@dataclass
class ImportSummary:
    """What an import did.

    Attributes
    ----------
    uploaded, skipped, relabeled : int
        New clips, clips the server already had, and existing clips whose label was updated.
    failed : list of (str, str)
        ``(file, reason)`` per failure.
    clip_ids : list of str
        Ids of every clip uploaded or found.
    ingest_failed : list of (str, str)
        With ``--wait``: ``(clip id, error)`` of clips whose ingestion failed.
    """

    uploaded: int = 0
    skipped: int = 0
    relabeled: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    clip_ids: list[str] = field(default_factory=list)
    ingest_failed: list[tuple[str, str]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether nothing failed."""
        return not self.failed and not self.ingest_failed


def _folder_skeleton(path: Path, all_asf: Sequence[Path]) -> Path | None:
    """Find the ASF of an AMC: the only one in its folder, else the one whose name starts it.

    The second rule covers the HDM05 layout, where ``HDM_bd_kick…amc`` takes
    ``asf/HDM_bd.asf``; the longest matching name wins.
    """
    here = [p for p in all_asf if p.parent == path.parent]
    if len(here) == 1:
        return here[0]
    stem = path.stem.lower()
    matches = [p for p in all_asf if stem.startswith(p.stem.lower())]
    if not matches:
        return None
    return max(matches, key=lambda p: (len(p.stem), str(p)))


def collect_items(
    source: Path, *, label: str | None = None, label_from_folder: bool = False
) -> list[ImportItem]:
    """List the clips of a folder or a manifest.

    Parameters
    ----------
    source : Path
        A folder, or a CSV manifest with a ``path`` column (and optional ``label``,
        ``skeleton``).
    label : str, optional
        Label for every clip (overrides the manifest's).
    label_from_folder : bool
        Folder import: label each clip with its parent folder's name.

    Returns
    -------
    list of ImportItem
        In a stable order (manifest order, or sorted paths).

    Raises
    ------
    ValueError
        When the source does not exist or the manifest lacks a ``path`` column.
    """
    if source.is_dir():
        files = sorted(p for p in source.rglob("*") if p.is_file() and not p.name.startswith("."))
        all_asf = [p for p in files if p.suffix.lower() == ".asf"]
        items = []
        for path in files:
            if path.suffix.lower() not in MOTION_EXTENSIONS:
                continue
            amc = path.suffix.lower() == ".amc"
            skeleton = _folder_skeleton(path, all_asf) if amc else None
            lab = label or (path.parent.name if label_from_folder else None)
            items.append(ImportItem(path=path, label=lab, skeleton=skeleton))
        return items
    if not source.is_file():
        raise ValueError(f"{source} is neither a folder nor a manifest file")
    with source.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if not reader.fieldnames or "path" not in reader.fieldnames:
            raise ValueError(f"{source}: a manifest needs a 'path' column")
        rows = list(reader)
    base = source.parent
    items = []
    for row in rows:
        skel = (row.get("skeleton") or "").strip()
        lab = label or (row.get("label") or "").strip() or None
        items.append(
            ImportItem(path=base / row["path"], label=lab, skeleton=base / skel if skel else None)
        )
    return items


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _detail(response: Any) -> str:
    try:
        detail = response.json().get("detail")
    except ValueError:
        detail = None
    return f"HTTP {response.status_code}: {detail or response.text[:200]}"


def _request(client: Any, method: str, url: str, **kwargs: Any) -> Any:
    """Send with retries on connection errors and 429/502/503/504 (exponential backoff)."""
    import httpx

    for attempt in range(1, _ATTEMPTS + 1):
        try:
            response = client.request(method, url, **kwargs)
        except httpx.TransportError:
            if attempt == _ATTEMPTS:
                raise
        else:
            if response.status_code not in _RETRY_STATUSES or attempt == _ATTEMPTS:
                return response
        time.sleep(0.5 * 2 ** (attempt - 1))
    raise AssertionError("unreachable")  # pragma: no cover


def _import_one(client: Any, item: ImportItem) -> tuple[str, str | None, bool]:
    """Upload one item unless the server has it; return (outcome, clip id, relabeled)."""
    sha = _sha256(item.path)
    found = _request(client, "GET", "/v1/clips", params={"sha256": sha})
    if found.status_code != 200:
        raise RuntimeError(_detail(found))
    existing = found.json()["items"]
    if existing:
        clip = existing[0]
        if item.label is not None and clip.get("label") != item.label:
            patched = _request(
                client, "PATCH", f"/v1/clips/{clip['id']}", json={"label": item.label}
            )
            if patched.status_code != 200:
                raise RuntimeError(_detail(patched))
            return "skipped", clip["id"], True
        return "skipped", clip["id"], False
    files: dict[str, tuple[str, bytes, str]] = {
        "file": (item.path.name, item.path.read_bytes(), "application/octet-stream")
    }
    if item.skeleton is not None:
        files["skeleton"] = (
            item.skeleton.name,
            item.skeleton.read_bytes(),
            "application/octet-stream",
        )
    data = {"label": item.label} if item.label else {}
    response = _request(client, "POST", "/v1/clips", files=files, data=data)
    if response.status_code not in (200, 202):
        raise RuntimeError(_detail(response))
    body = response.json()
    if "items" in body:  # a zip: several clips
        return ("uploaded" if response.status_code == 202 else "skipped"), None, False
    return ("uploaded" if response.status_code == 202 else "skipped"), body["id"], False


def _wait_for_ingest(client: Any, clip_ids: Sequence[str], summary: ImportSummary) -> None:
    from tqdm import tqdm

    pending = list(clip_ids)
    with tqdm(total=len(pending), desc="ingesting", unit="clip") as bar:
        while pending:
            still = []
            for cid in pending:
                response = _request(client, "GET", f"/v1/clips/{cid}")
                if response.status_code != 200:
                    summary.ingest_failed.append((cid, _detail(response)))
                    bar.update(1)
                    continue
                clip = response.json()
                if clip["status"] == "ready":
                    bar.update(1)
                elif clip["status"] == "failed":
                    summary.ingest_failed.append((f"{cid} ({clip['name']})", clip["error"] or ""))
                    bar.update(1)
                else:
                    still.append(cid)
            pending = still
            if pending:
                time.sleep(0.5)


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
) -> ImportSummary:
    """Upload items to a server, skipping what it already holds.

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
        A client to use instead of one built from ``url`` and the credentials (tests pass a
        ``TestClient``).

    Returns
    -------
    ImportSummary
        Counts and failures.
    """
    import httpx
    from tqdm import tqdm

    headers = {}
    if api_key:
        headers["X-API-Key"] = api_key
    if token:
        headers["Authorization"] = f"Bearer {token}"
    items = list(items)
    summary = ImportSummary()
    if client is None:
        client = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout_s)
    with client:
        with (
            ThreadPoolExecutor(max_workers=max(1, jobs)) as pool,
            tqdm(total=len(items), desc="uploading", unit="clip", disable=not progress) as bar,
        ):
            futures = {pool.submit(_import_one, client, item): item for item in items}
            for future in as_completed(futures):
                item = futures[future]
                try:
                    outcome, clip_id, relabeled = future.result()
                except (OSError, RuntimeError, httpx.HTTPError) as exc:
                    summary.failed.append((str(item.path), str(exc) or type(exc).__name__))
                else:
                    if outcome == "uploaded":
                        summary.uploaded += 1
                    else:
                        summary.skipped += 1
                    summary.relabeled += int(relabeled)
                    if clip_id is not None:
                        summary.clip_ids.append(clip_id)
                bar.update(1)
        if wait and summary.clip_ids:
            _wait_for_ingest(client, summary.clip_ids, summary)
    return summary


def main_import(args: argparse.Namespace) -> int:
    """Run ``kinemetric import``; return 0 when every clip made it, 1 otherwise."""
    import httpx

    if args.retrain and not args.token:
        _out("kinemetric import: --retrain needs --token (the admin token)", err=True)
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
    summary = import_items(
        items,
        url=args.url,
        api_key=args.api_key,
        token=args.token,
        jobs=args.jobs,
        wait=args.wait,
        timeout_s=args.timeout,
    )
    _out(
        f"{len(items)} files: {summary.uploaded} uploaded, {summary.skipped} already on the "
        f"server ({summary.relabeled} relabeled), {len(summary.failed)} failed"
    )
    for path, reason in summary.failed:
        _out(f"  FAILED {path}: {reason}")
    if args.wait:
        _out(f"ingestion: {len(summary.ingest_failed)} clips failed")
        for clip, reason in summary.ingest_failed:
            _out(f"  FAILED {clip}: {reason}")
    if args.retrain:
        with httpx.Client(base_url=args.url.rstrip("/"), timeout=args.timeout) as client:
            headers = {"Authorization": f"Bearer {args.token}"}
            if args.api_key:
                headers["X-API-Key"] = args.api_key
            response = client.post("/v1/admin/retrain", json={}, headers=headers)
        if response.status_code == 202:
            job = response.json()
            _out(f"training queued: job {job['job_id']}, model version {job['model_version']}")
        else:
            _out(f"retrain refused: {_detail(response)}", err=True)
            return 1
    return 0 if summary.ok else 1
