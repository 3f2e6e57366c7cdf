"""A Python client of the Kinemetric HTTP API (docs/API.md), on httpx.

>>> from kinemetric.client import Client
>>> with Client("http://127.0.0.1:8000", admin_token="…") as km:  # doctest: +SKIP
...     clip = km.upload("walk_01.bvh", label="walk")
...     km.wait_for_clips([clip["id"]])
...     job = km.wait_for_job(km.retrain()["job_id"], progress=print)
...     hits = km.search(clip["id"], k=5)["results"]

Every call retries on a connection error, a timeout, and the answers that mean "try again"
(429, 502, 503, 504), with exponential backoff (honouring ``Retry-After``), and raises
:class:`ClientError` with the HTTP status and the service's ``detail`` otherwise. The API key
goes with every call; the admin token only with ``/v1/admin/*`` calls.

This module is part of the pure library: it imports httpx, never the service.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import math
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NotRequired, TypedDict
from urllib.parse import quote, urlsplit

import httpx

from kinemetric.errors import KinemetricError

__all__ = [
    "MOTION_EXTENSIONS",
    "Client",
    "ClientError",
    "ImportItem",
    "ImportSummary",
    "SearchAnswer",
    "SegmentAnswer",
    "ServerUnreachable",
    "check_url",
    "collect_items",
    "find_skeleton",
    "nearby_skeleton",
]

MOTION_EXTENSIONS = (".bvh", ".amc", ".c3d", ".npz", ".json")
"""File extensions a folder import uploads (the server decides the format by content)."""

RETRY_STATUSES = frozenset({429, 502, 503, 504})
"""Answers retried with backoff: the server is busy, restarting or behind a proxy that is."""

JOB_DONE_STATUSES = frozenset({"done", "failed", "cancelled"})
"""Job statuses that do not change any more."""

_NOT_BASE = frozenset({"v1", "ui", "docs", "redoc", "healthz"})
"""Last path segments of a URL that is a page of the server rather than its base URL."""

FileArg = str | Path | tuple[str, bytes]
"""A file to send: a path, or ``(file name, bytes)``."""

Metric = Literal["learned", "euclidean"]


class Job(TypedDict, total=False):
    """A job as ``GET /v1/jobs/{id}`` answers it (docs/API.md, "Models and training")."""

    id: str
    kind: str
    status: str
    attempts: int
    error: str | None
    progress: float
    message: str | None
    clip_id: str | None
    model_version: int | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    trigger: str | None  # a train job's: "admin", "reindex" or "auto"
    reason: str | None


class SearchHit(TypedDict):
    """One result of a search: a stored clip and its distance to the query."""

    clip_id: str
    distance: float
    label: str | None
    name: str


class SearchAnswer(TypedDict):
    """A search answer: the model version and metric it was computed under, and the hits."""

    model_version: int | None
    metric: str
    query: dict[str, Any]
    results: list[SearchHit]
    offset: NotRequired[int]  # rank of the first result (servers since issue 14)
    next_cursor: NotRequired[str | None]  # pass as ``cursor`` for the next page


class SegmentHit(TypedDict):
    """One moment of a stored clip found by a segment search (seconds from its first frame)."""

    clip_id: str
    start_s: float
    end_s: float
    distance: float
    label: str | None
    name: str


class SegmentAnswer(TypedDict):
    """A segment search answer (``"target": "segments"``): the moments nearest first."""

    model_version: int | None
    metric: str
    target: str
    query: dict[str, Any]
    results: list[SegmentHit]
    windows: int  # how many windows were searched
    clips_without_windows: int  # indexed clips whose windows are not computed yet
    refined: int  # hits of the answer whose range was refined (0 without refine)


class MissingSkeleton(OSError):
    """An AMC file of an import has no ASF: it is not sent (the server would refuse it)."""


class ClientError(KinemetricError):
    """The server refused a call, or could not be reached.

    Parameters
    ----------
    message : str
        The service's ``detail`` (or what went wrong on the way).
    status : int, optional
        The HTTP status; None when no answer came (see :class:`ServerUnreachable`).
    method, path : str
        The call, e.g. ``"POST"``, ``"/v1/search"``.
    """

    def __init__(
        self, message: str, *, status: int | None = None, method: str = "", path: str = ""
    ):
        super().__init__(message)
        self.detail, self.status, self.method, self.path = message, status, method, path

    def __str__(self) -> str:  # "HTTP 404 on GET /v1/clips/c_x: no clip 'c_x'"
        where = f" on {self.method} {self.path}" if self.method else ""
        head = f"HTTP {self.status}" if self.status is not None else "no answer"
        return f"{head}{where}: {self.detail}"


class ServerUnreachable(ClientError):
    """No answer after every retry: connection refused, DNS failure or timeouts."""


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
        After :meth:`Client.wait_for_clips`: ``(clip, error)`` of clips whose ingestion failed.
    aborted : str or None
        Why the import stopped before the end (the server became unreachable), or None.
    not_tried : int
        Files left unsent because the import stopped.
    """

    uploaded: int = 0
    skipped: int = 0
    relabeled: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    clip_ids: list[str] = field(default_factory=list)
    ingest_failed: list[tuple[str, str]] = field(default_factory=list)
    aborted: str | None = None
    not_tried: int = 0

    @property
    def ok(self) -> bool:
        """Whether every file made it."""
        return not self.failed and not self.ingest_failed and self.aborted is None

    def failure_counts(self) -> dict[str, int]:
        """Count the failures by reason (``"HTTP 415"``, ``"file not found"``…), most first."""
        counts: dict[str, int] = {}
        for _, reason in self.failed:
            key = (
                reason.split(":", 1)[0]
                if reason.startswith(("HTTP ", "server unreachable"))
                else reason
            )
            key = key.split(" on ", 1)[0]
            counts[key] = counts.get(key, 0) + 1
        return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def find_skeleton(amc: Path, candidates: Sequence[Path]) -> Path | None:
    """Find the ASF of an AMC: the only one in its folder, else the one whose name starts it.

    The second rule covers the HDM05 layout, where ``HDM_bd_kick…amc`` takes
    ``asf/HDM_bd.asf``; the longest matching name wins.

    Parameters
    ----------
    amc : Path
        The motion file.
    candidates : sequence of Path
        The ASF files to choose from.

    Returns
    -------
    Path or None
        The skeleton, or None when no rule finds one.
    """
    here = [p for p in candidates if p.parent == amc.parent]
    if len(here) == 1:
        return here[0]
    stem = amc.stem.lower()
    matches = [p for p in candidates if stem.startswith(p.stem.lower())]
    if not matches:
        return None
    return max(matches, key=lambda p: (len(p.stem), str(p)))


def nearby_skeleton(amc: Path) -> Path | None:
    """Find the ASF of an AMC file the way a folder import does.

    The candidates are the ASF files of the AMC's folder, of its parent folder and of that
    parent's subfolders (the HDM05 layout ``asf/HDM_bd.asf`` beside ``kick/HDM_bd_….amc``);
    :func:`find_skeleton` chooses: the only one of the AMC's folder, else the longest whose name
    begins the AMC's.

    Parameters
    ----------
    amc : Path
        The motion file.

    Returns
    -------
    Path or None
        The skeleton found, or None.
    """
    folder = amc.resolve().parent
    candidates: set[Path] = set()
    for pattern_root, pattern in ((folder, "*"), (folder.parent, "*"), (folder.parent, "*/*")):
        candidates.update(
            p for p in pattern_root.glob(pattern) if p.is_file() and p.suffix.lower() == ".asf"
        )
    return find_skeleton(amc.resolve(), sorted(candidates))


def collect_items(
    source: Path, *, label: str | None = None, label_from_folder: bool = False
) -> list[ImportItem]:
    """List the clips of a folder or a manifest.

    Parameters
    ----------
    source : Path
        A folder (every motion file below it; an AMC takes its ASF by :func:`find_skeleton`),
        one motion file (an AMC takes its ASF by :func:`nearby_skeleton`), or a CSV manifest
        with a ``path`` column (and optional ``label``, ``skeleton``; paths relative to the
        manifest).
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
        When the source does not exist, is not a UTF-8 CSV, or lacks a ``path`` column.
    """
    source = Path(source)
    if source.is_dir():
        files = sorted(p for p in source.rglob("*") if p.is_file() and not p.name.startswith("."))
        all_asf = [p for p in files if p.suffix.lower() == ".asf"]
        items = []
        for path in files:
            if path.suffix.lower() not in MOTION_EXTENSIONS:
                continue
            amc = path.suffix.lower() == ".amc"
            skeleton = find_skeleton(path, all_asf) if amc else None
            lab = label or (path.parent.name if label_from_folder else None)
            items.append(ImportItem(path=path, label=lab, skeleton=skeleton))
        return items
    if not source.exists():
        raise ValueError(f"{source} does not exist (give a folder of clips or a manifest CSV)")
    if not source.is_file():
        raise ValueError(f"{source} is neither a folder nor a manifest file")
    if source.suffix.lower() in MOTION_EXTENSIONS:  # one clip
        amc = source.suffix.lower() == ".amc"
        lab = label or (source.resolve().parent.name if label_from_folder else None)
        return [
            ImportItem(path=source, label=lab, skeleton=nearby_skeleton(source) if amc else None)
        ]
    try:
        with source.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            if not reader.fieldnames or "path" not in reader.fieldnames:
                raise ValueError(f"{source}: a manifest needs a 'path' column")
            rows = list(reader)
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{source} is not a UTF-8 text file (byte {exc.start}: {exc.reason}); a manifest is "
            "a CSV with a 'path' column (and optional 'label', 'skeleton')"
        ) from None
    except csv.Error as exc:
        raise ValueError(f"{source}: not a readable CSV manifest: {exc}") from None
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
    with path.open("rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()  # chunked: memory stays flat


def _file_part(arg: FileArg) -> tuple[str, bytes, str]:
    if isinstance(arg, tuple):
        name, data = arg
        return name, data, "application/octet-stream"
    path = Path(arg)
    return path.name, path.read_bytes(), "application/octet-stream"


def check_url(url: str) -> str:
    """Check a server base URL; return it, or raise ``ValueError`` saying what is wrong.

    Parameters
    ----------
    url : str
        E.g. ``"http://127.0.0.1:8000"``.

    Returns
    -------
    str
        The URL, unchanged.

    Raises
    ------
    ValueError
        When it is not ``http://`` or ``https://`` with a host, or carries a query, a fragment
        or control characters.
    """
    if not isinstance(url, str) or any(ord(ch) < 32 or ord(ch) == 127 for ch in url):
        raise ValueError(f"the server URL {url!r} holds control characters")
    parts = urlsplit(url.strip())
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError(
            f"the server URL {url!r} is not an http:// or https:// URL with a host "
            "(e.g. http://127.0.0.1:8000)"
        )
    try:
        parts.port  # noqa: B018 (a port out of range or not a number raises here)
    except ValueError as exc:
        raise ValueError(f"the server URL {url!r} has a bad port: {exc}") from exc
    if parts.query or parts.fragment:
        raise ValueError(f"the server URL {url!r} must not carry a query or a fragment")
    return url


def _segment(value: object) -> str:
    """One path segment of an id: ``?`` or ``#`` stay inside it; ``/`` or controls are refused."""
    text = str(value)
    if not text or "/" in text or text in (".", "..") or any(ord(c) < 32 for c in text):
        raise ValueError(f"{text!r} is not an id (c_…, j_…, or a model version)")
    return quote(text, safe="")


def _check_k(k: object) -> int:
    """Check ``k`` of a search before sending it (NaN is not even JSON)."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"k={k!r} must be a whole number >= 1")
    return k


def _search_body(
    query: Mapping[str, Any],
    k: int,
    metric: str,
    label: str | None,
    exclude_self: bool,
    flt: Mapping[str, Any] | None,
    offset: int,
    cursor: str | None,
) -> dict[str, Any]:
    """Build the body of ``POST /v1/search``, sending only what differs from the defaults."""
    body: dict[str, Any] = {**query, "k": _check_k(k), "metric": metric}
    if label is not None:
        body["label"] = label
    if not exclude_self:
        body["exclude_self"] = False
    if flt is not None:
        body["filter"] = dict(flt)
    if offset:
        body["offset"] = offset
    if cursor is not None:
        body["cursor"] = cursor
    return body


def _upload_fields(k: int, metric: str, label: str | None) -> dict[str, str]:
    """Return the form fields every ``POST /v1/search/upload`` sends."""
    data = {"k": str(_check_k(k)), "metric": metric}
    if label is not None:
        data["label"] = label
    return data


def _detail(response: httpx.Response) -> str:
    try:
        body = response.json()
    except ValueError:
        body = None
    detail = body.get("detail") if isinstance(body, dict) else None
    if isinstance(detail, str) and detail:
        return detail
    if detail is not None:
        return str(detail)
    return response.text[:200] or response.reason_phrase or "no detail"


class Client:
    """A client of one Kinemetric server.

    Parameters
    ----------
    url : str
        Server base URL, e.g. ``"http://127.0.0.1:8000"``.
    api_key : str, optional
        Sent as ``X-API-Key`` with every call (servers with ``KINEMETRIC_API_KEYS``).
    admin_token : str, optional
        Sent as ``Authorization: Bearer …`` with the ``/v1/admin/*`` calls only.
    timeout_s : float
        Timeout of each request (connect, read, write), seconds.
    retries : int
        Extra attempts after a connection error, a timeout or a 429/502/503/504.
    backoff_s : float
        Delay before the first retry, seconds; doubled after each (at most 30 s, or the
        server's ``Retry-After``).
    http : httpx.Client, optional
        The transport to use instead of one built from ``url`` (tests pass FastAPI's
        ``TestClient``); the caller keeps ownership of it.
    """

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        *,
        api_key: str | None = None,
        admin_token: str | None = None,
        timeout_s: float = 60.0,
        retries: int = 3,
        backoff_s: float = 0.5,
        http: httpx.Client | None = None,
    ) -> None:
        if not isinstance(retries, int) or retries < 0:
            raise ValueError(f"retries={retries!r} must be an integer >= 0")
        if not (isinstance(timeout_s, int | float) and math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s={timeout_s!r} must be a finite number of seconds > 0")
        if not (isinstance(backoff_s, int | float) and math.isfinite(backoff_s) and backoff_s >= 0):
            raise ValueError(f"backoff_s={backoff_s!r} must be a finite number of seconds >= 0")
        if http is None:
            check_url(url)
        self.url = url.rstrip("/")
        self.api_key = api_key
        self.admin_token = admin_token
        self.timeout_s = timeout_s
        self.retries = retries
        self.backoff_s = backoff_s
        self._owns_http = http is None
        self._http = (
            http if http is not None else httpx.Client(base_url=self.url, timeout=timeout_s)
        )
        self._sleep: Callable[[float], None] = time.sleep

    # ------------------------------------------------------------------------------ plumbing
    def close(self) -> None:
        """Close the connection pool (when this client made it)."""
        if self._owns_http:
            self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _headers(self, path: str) -> dict[str, str]:
        headers = {}
        if self.api_key:
            headers["X-API-Key"] = self.api_key
        if self.admin_token and path.startswith("/v1/admin/"):
            headers["Authorization"] = f"Bearer {self.admin_token}"
        return headers

    def _delay(self, attempt: int, response: httpx.Response | None) -> float:
        delay = min(self.backoff_s * 2**attempt, 30.0)
        if response is not None:
            with contextlib.suppress(ValueError):
                delay = min(max(delay, float(response.headers.get("Retry-After", 0))), 30.0)
        return delay

    def request(
        self,
        method: str,
        path: str,
        *,
        ok: Iterable[int] = (200,),
        files: dict[str, FileArg] | None = None,
        **kwargs: Any,
    ) -> httpx.Response:
        """Send one call with retries; return the answer when its status is in ``ok``.

        Parameters
        ----------
        method, path : str
            E.g. ``"GET"``, ``"/v1/clips"``.
        ok : iterable of int
            Statuses that are a success.
        files : dict, optional
            Multipart file parts (read again on every attempt).
        **kwargs
            Passed to :meth:`httpx.Client.request` (``json``, ``data``, ``params``).

        Returns
        -------
        httpx.Response
            The answer.

        Raises
        ------
        ServerUnreachable
            When no answer came after every retry.
        ClientError
            When the answer's status is not in ``ok``, with the service's ``detail``.
        """
        ok = frozenset(ok)
        response: httpx.Response | None = None
        for attempt in range(self.retries + 1):
            parts = {name: _file_part(arg) for name, arg in files.items()} if files else None
            try:
                response = self._http.request(
                    method,
                    path,
                    headers=self._headers(path),
                    files=parts,
                    **kwargs,
                )
            except httpx.TransportError as exc:
                if attempt == self.retries:
                    reason = str(exc) or type(exc).__name__
                    raise ServerUnreachable(
                        f"cannot reach the Kinemetric server at {self.url or 'the test client'} "
                        f"({reason}) after {attempt + 1} attempts; is it running "
                        "(kinemetric serve), and is the URL right?",
                        method=method,
                        path=path,
                    ) from exc
                self._sleep(self._delay(attempt, None))
                continue
            if response.status_code in RETRY_STATUSES and attempt < self.retries:
                self._sleep(self._delay(attempt, response))
                continue
            break
        assert response is not None  # the loop either returns, raises or sets it
        if response.status_code not in ok:
            detail = _detail(response)
            last = urlsplit(self.url).path.rstrip("/").rsplit("/", 1)[-1]
            if response.status_code == 404 and (detail == "Not Found" or last in _NOT_BASE):
                detail = (  # no such route at all, or a URL that names a page of the server
                    f"{detail}: the server at {self.url or 'this URL'} has no {path}; is the "
                    "URL the Kinemetric server's base URL, without /v1 or /ui "
                    "(e.g. http://127.0.0.1:8000)?"
                )
            raise ClientError(detail, status=response.status_code, method=method, path=path)
        return response

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self.request(method, path, **kwargs).json()

    # ------------------------------------------------------------------------- operations
    def health(self) -> dict[str, Any]:
        """Check that a Kinemetric server answers at the URL (``GET /healthz``).

        Returns
        -------
        dict
            ``{"status": "ok", "version": "…"}`` (``version`` from servers that send it).

        Raises
        ------
        ServerUnreachable
            When nothing answers.
        ClientError
            When something answers that is not a Kinemetric server (a 404 on ``/healthz``
            means a wrong URL: another service, or a path prefix that does not belong).
        """
        try:
            body = self._json("GET", "/healthz")
        except ServerUnreachable:
            raise
        except ClientError as exc:
            raise ClientError(
                f"{self.url or 'the server'} answered HTTP {exc.status} to GET /healthz: this is "
                "not a Kinemetric server, or not its base URL (give the URL without /v1 or "
                "/ui, e.g. http://127.0.0.1:8000)",
                status=exc.status,
                method="GET",
                path="/healthz",
            ) from exc
        except ValueError as exc:
            raise ClientError(
                f"{self.url} answered GET /healthz with something that is not JSON: this is "
                "not a Kinemetric server",
                status=200,
                method="GET",
                path="/healthz",
            ) from exc
        if not isinstance(body, dict) or body.get("status") != "ok":
            raise ClientError(
                f"{self.url} answered GET /healthz with {body!r}, not a Kinemetric health answer",
                status=200,
                method="GET",
                path="/healthz",
            )
        return body

    def ready(self) -> dict[str, Any]:
        """``GET /readyz``: the database answers and its schema is current (else 503, raised)."""
        return self._json("GET", "/readyz")

    def wait_until_up(
        self,
        *,
        ready: bool = False,
        timeout_s: float = 120.0,
        poll_s: float = 0.1,
        alive: Callable[[], bool] | None = None,
    ) -> dict[str, Any]:
        """Wait for a server that is starting: poll until it answers ``/healthz`` (or ``/readyz``).

        One try per poll, without this client's retries: a refused connection, a timeout or a
        503 (``/readyz`` before the schema is current) means "not yet".

        Parameters
        ----------
        ready : bool
            Wait for ``GET /readyz`` (database reachable, schema current) instead of
            ``GET /healthz`` (the process answers).
        timeout_s : float
            Give up after this many seconds.
        poll_s : float
            Seconds between tries.
        alive : callable, optional
            Whether the server's process still runs (e.g. ``lambda: proc.poll() is None``):
            when it returns False the wait ends at once instead of at the deadline.

        Returns
        -------
        dict
            The answer's body.

        Raises
        ------
        ServerUnreachable
            When the deadline passes, or ``alive()`` says the process ended.
        ClientError
            When ``/healthz`` answers something that is not a Kinemetric server (see
            :meth:`health`).
        """
        path = "/readyz" if ready else "/healthz"
        deadline = time.monotonic() + timeout_s
        probe = Client(self.url, api_key=self.api_key, retries=0, http=self._http)
        last = "no answer yet"
        while True:
            if alive is not None and not alive():
                raise ServerUnreachable(
                    f"the server's process ended before it answered GET {path} at {self.url}",
                    method="GET",
                    path=path,
                )
            try:
                return probe.ready() if ready else probe.health()
            except ServerUnreachable as exc:
                last = exc.detail
            except ClientError as exc:
                if not ready or exc.status != 503:
                    raise
                last = str(exc)
            if time.monotonic() > deadline:
                raise ServerUnreachable(
                    f"the server at {self.url} did not answer GET {path} within "
                    f"{timeout_s:g} s ({last})",
                    method="GET",
                    path=path,
                )
            self._sleep(poll_s)

    # ------------------------------------------------------------------------------ clips
    def upload(
        self,
        file: FileArg,
        *,
        label: str | None = None,
        skeleton: FileArg | None = None,
        name: str | None = None,
    ) -> dict[str, Any]:
        """Upload one motion file (``POST /v1/clips``).

        Parameters
        ----------
        file : path or (name, bytes)
            BVH, AMC, C3D, joint arrays (NPZ/JSON), or a zip of one ASF and its AMCs.
        label : str, optional
            The clip's label.
        skeleton : path or (name, bytes), optional
            The ASF of an AMC.
        name : str, optional
            The clip's name (default: the file name without its extension).

        Returns
        -------
        dict
            The ``Clip`` (``"duplicate": true`` when the bytes were stored before), or
            ``{"items": [Clip, …]}`` for a zip.
        """
        files: dict[str, FileArg] = {"file": file}
        if skeleton is not None:
            files["skeleton"] = skeleton
        data = {k: v for k, v in (("label", label), ("name", name)) if v}
        return self._json("POST", "/v1/clips", ok=(200, 202), files=files, data=data)

    def clip(self, clip_id: str) -> dict[str, Any]:
        """``GET /v1/clips/{id}``: one clip."""
        return self._json("GET", f"/v1/clips/{_segment(clip_id)}")

    def download(self, clip_id: str) -> bytes:
        """``GET /v1/clips/{id}/file``: the bytes of the file as uploaded."""
        return self.request("GET", f"/v1/clips/{_segment(clip_id)}/file").content

    def find_clip(self, sha256: str) -> dict[str, Any] | None:
        """Return the clip holding the bytes with this SHA-256 (hex), or None."""
        items = self._json("GET", "/v1/clips", params={"sha256": sha256})["items"]
        return items[0] if items else None

    def clips(
        self, *, label: str | None = None, status: str | None = None, page_size: int = 500
    ) -> Iterator[dict[str, Any]]:
        """Every clip, in upload order, following ``next_cursor`` page by page."""
        params: dict[str, Any] = {"limit": page_size}
        if label is not None:
            params["label"] = label
        if status is not None:
            params["status"] = status
        return self._pages("/v1/clips", params)

    def _pages(self, path: str, params: dict[str, Any]) -> Iterator[dict[str, Any]]:
        """Every item of a paged listing, following ``next_cursor``."""
        while True:
            page = self._json("GET", path, params=params)
            yield from page["items"]
            if not page.get("next_cursor"):
                return
            params = {**params, "cursor": page["next_cursor"]}

    def update_clip(self, clip_id: str, **fields: str | None) -> dict[str, Any]:
        """``PATCH /v1/clips/{id}`` with ``label`` and/or ``name``."""
        return self._json("PATCH", f"/v1/clips/{_segment(clip_id)}", json=fields)

    def delete_clip(self, clip_id: str) -> None:
        """``DELETE /v1/clips/{id}``."""
        self.request("DELETE", f"/v1/clips/{_segment(clip_id)}", ok=(204,))

    def wait_for_clips(
        self,
        clip_ids: Sequence[str],
        *,
        progress: Callable[[int, int], None] | None = None,
        poll_s: float = 0.5,
        timeout_s: float | None = None,
    ) -> dict[str, dict[str, Any]]:
        """Wait until every clip is ``ready`` or ``failed``.

        Parameters
        ----------
        clip_ids : sequence of str
            The clips.
        progress : callable (done, total), optional
            Called whenever more clips have finished.
        poll_s : float
            Seconds between polls.
        timeout_s : float, optional
            Give up after this many seconds (``TimeoutError``).

        Returns
        -------
        dict
            Clip id to its final ``Clip``.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        final: dict[str, dict[str, Any]] = {}
        pending = list(dict.fromkeys(clip_ids))
        total = len(pending)
        while pending:
            still = []
            for cid in pending:
                clip = self.clip(cid)
                if clip["status"] in ("ready", "failed"):
                    final[cid] = clip
                else:
                    still.append(cid)
            if progress is not None and len(still) != len(pending):
                progress(total - len(still), total)
            pending = still
            if pending:
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"{len(pending)} of {total} clips still not ingested")
                self._sleep(poll_s)
        return final

    def import_items(
        self,
        items: Iterable[ImportItem],
        *,
        jobs: int = 4,
        max_connection_errors: int = 3,
        progress: Callable[[ImportItem, str], None] | None = None,
    ) -> ImportSummary:
        """Upload clips, skipping (and relabelling) those the server already holds.

        Resumable: a clip whose bytes the server has (same SHA-256) is not sent again, only
        relabelled when its label differs. Stops early, with ``summary.aborted`` set, after
        ``max_connection_errors`` consecutive files found the server unreachable.

        Parameters
        ----------
        items : iterable of ImportItem
            From :func:`collect_items`.
        jobs : int
            Parallel uploads.
        max_connection_errors : int
            Consecutive unreachable-server failures that stop the import.
        progress : callable (item, outcome), optional
            Called after each file with ``"uploaded"``, ``"skipped"`` or ``"failed"``.

        Returns
        -------
        ImportSummary
            Counts and failures.
        """
        items = list(items)
        summary = ImportSummary()
        stop = threading.Event()
        lock = threading.Lock()
        streak = [0]  # files in a row that found the server unreachable, counted by the uploaders

        def one(item: ImportItem) -> tuple[str, str | None, bool] | None:
            if stop.is_set():
                return None
            try:
                result = self._import_one(item)
            except ServerUnreachable:
                with lock:  # decided here, so that no upload starts after the streak is reached
                    streak[0] += 1
                    if streak[0] >= max_connection_errors:
                        stop.set()
                raise
            except Exception:
                with lock:
                    streak[0] = 0
                raise
            with lock:
                streak[0] = 0
            return result

        with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
            futures = {pool.submit(one, item): item for item in items}
            for future in as_completed(futures):
                item = futures[future]
                if future.cancelled():  # counted in not_tried below
                    continue
                try:
                    result = future.result()
                except ServerUnreachable as exc:
                    summary.failed.append((str(item.path), f"server unreachable: {exc.detail}"))
                    outcome = "failed"
                    if stop.is_set() and summary.aborted is None:
                        summary.aborted = (
                            f"stopped after {max_connection_errors} files in a row found the "
                            f"server unreachable: {exc.detail}"
                        )
                        for other in futures:
                            other.cancel()
                except (OSError, ClientError) as exc:
                    reason = (
                        "file not found"
                        if isinstance(exc, FileNotFoundError)
                        else str(exc) or type(exc).__name__
                    )
                    if isinstance(exc, ClientError):
                        reason = f"HTTP {exc.status}: {exc.detail}"
                    summary.failed.append((str(item.path), reason))
                    outcome = "failed"
                else:
                    if result is None:  # skipped because the import stopped
                        summary.not_tried += 1
                        continue
                    kind, clip_id, relabeled = result
                    outcome = kind
                    if kind == "uploaded":
                        summary.uploaded += 1
                    else:
                        summary.skipped += 1
                    summary.relabeled += int(relabeled)
                    if clip_id is not None:
                        summary.clip_ids.append(clip_id)
                if progress is not None:
                    progress(item, outcome)
            summary.not_tried += sum(1 for f in futures if f.cancelled())
        return summary

    def _import_one(self, item: ImportItem) -> tuple[str, str | None, bool]:
        existing = self.find_clip(_sha256(item.path))
        if existing is not None:
            if item.label is not None and existing.get("label") != item.label:
                self.update_clip(existing["id"], label=item.label)
                return "skipped", existing["id"], True
            return "skipped", existing["id"], False
        if item.skeleton is not None and not item.skeleton.is_file():
            raise FileNotFoundError(f"skeleton {item.skeleton} not found")
        if item.skeleton is None and item.path.suffix.lower() == ".amc":
            raise MissingSkeleton(
                "an AMC needs its ASF and none was found for it: put the .asf in its folder (or "
                "its parent's), or list it in a manifest's 'skeleton' column"
            )
        body = self.upload(item.path, label=item.label, skeleton=item.skeleton)
        if "items" in body:  # a zip: several clips
            new = any(not c.get("duplicate") for c in body["items"])
            return ("uploaded" if new else "skipped"), None, False
        return ("skipped" if body.get("duplicate") else "uploaded"), body["id"], False

    def import_path(
        self,
        source: str | Path,
        *,
        label: str | None = None,
        label_from_folder: bool = False,
        jobs: int = 4,
    ) -> ImportSummary:
        """Import a folder or a manifest CSV (:func:`collect_items`, then :meth:`import_items`)."""
        items = collect_items(Path(source), label=label, label_from_folder=label_from_folder)
        return self.import_items(items, jobs=jobs)

    # ----------------------------------------------------------------------------- search
    def search(
        self,
        clip_id: str,
        *,
        k: int = 10,
        metric: Metric = "learned",
        label: str | None = None,
        exclude_self: bool = True,
        filter: Mapping[str, Any] | None = None,  # noqa: A002 - the API's name
        offset: int = 0,
        cursor: str | None = None,
    ) -> SearchAnswer:
        """Find the ``k`` stored clips nearest to a stored clip (``POST /v1/search``).

        ``filter`` is the API's filter object (``{"labels": ["walk"], "max_fps": 60}``, API.md
        "Filters, pages and batches"); ``offset`` or ``cursor`` (an answer's ``next_cursor``)
        ask for a later page of the same ranking.
        """
        return self._json(
            "POST",
            "/v1/search",
            json=_search_body(
                {"clip_id": clip_id}, k, metric, label, exclude_self, filter, offset, cursor
            ),
        )

    def search_batch(self, queries: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        """Answer up to 100 searches together (``POST /v1/search/batch``).

        Each query is a ``POST /v1/search`` body (``{"clip_id": …, "k": 5, "filter": …}``);
        the answer is ``{"model_version", "descriptor", "answers": [SearchAnswer, …]}`` in the
        order of ``queries``, all under one model version.
        """
        return self._json("POST", "/v1/search/batch", json={"queries": [dict(q) for q in queries]})

    def search_by_name(
        self,
        name: str,
        *,
        k: int = 10,
        metric: Metric = "learned",
        label: str | None = None,
        exclude_self: bool = True,
    ) -> SearchAnswer:
        """Search by the one live clip named ``name`` (``clip_name``; 422 when several are)."""
        return self._search({"clip_name": name}, k, metric, label, exclude_self)

    def search_like(
        self,
        positive: Sequence[str],
        negative: Sequence[str] = (),
        *,
        negative_weight: float | None = None,
        k: int = 10,
        metric: Metric = "learned",
        label: str | None = None,
        exclude_self: bool = True,
    ) -> SearchAnswer:
        """More like these: clips near the ``positive`` ids and away from the ``negative`` ones.

        ``negative_weight`` None leaves the server's default (API.md, "More like these").
        """
        query: dict[str, Any] = {"positive": list(positive)}
        if negative:
            query["negative"] = list(negative)
        if negative_weight is not None:
            query["negative_weight"] = negative_weight
        return self._search(query, k, metric, label, exclude_self)

    def _search(
        self,
        query: dict[str, Any],
        k: int,
        metric: Metric,
        label: str | None,
        exclude_self: bool,
    ) -> Any:  # a SearchAnswer, or a SegmentAnswer for "target": "segments"
        body = _search_body(query, k, metric, label, exclude_self, None, 0, None)
        return self._json("POST", "/v1/search", json=body)

    def search_segments(
        self,
        clip_id: str | None = None,
        *,
        clip_name: str | None = None,
        start_s: float | None = None,
        end_s: float | None = None,
        k: int = 10,
        metric: Metric = "learned",
        label: str | None = None,
        exclude_self: bool = True,
        refine: bool | None = None,
        refine_candidates: int | None = None,
    ) -> SegmentAnswer:
        """Find the ``k`` moments inside stored clips nearest to a stored clip or a range of it.

        The clip is ``clip_id`` or the one live clip named ``clip_name``; ``start_s`` to
        ``end_s`` (seconds; both or neither) queries that time range of it
        (``"target": "segments"``; API.md "Segment search"). ``refine``: refine the best hits'
        ranges from their clips' frames (None: the server's default; API.md "Refining segment
        hits"), the first ``refine_candidates`` of them (None: the server's default; it goes
        with ``refine=True``, else the server answers 422).
        """
        if (clip_id is None) == (clip_name is None):
            raise ValueError("give the query clip's clip_id or its clip_name (one of them)")
        if (start_s is None) != (end_s is None):
            raise ValueError("start_s and end_s go together: give both or neither")
        query: dict[str, Any] = {"target": "segments"}
        query.update({"clip_id": clip_id} if clip_id is not None else {"clip_name": clip_name})
        if start_s is not None:
            query.update(start_s=float(start_s), end_s=float(end_s))  # type: ignore[arg-type]
        if refine is not None:
            query["refine"] = bool(refine)
        if refine_candidates is not None:
            query["refine_candidates"] = int(refine_candidates)
        return self._search(query, k, metric, label, exclude_self)

    def labels(self) -> list[dict[str, Any]]:
        """Every label with its live and ready clip counts, sorted (``GET /v1/labels``)."""
        return self._json("GET", "/v1/labels")["items"]

    def search_by_file(
        self,
        file: FileArg,
        *,
        k: int = 10,
        metric: Metric = "learned",
        label: str | None = None,
        skeleton: FileArg | None = None,
        filter: Mapping[str, Any] | None = None,  # noqa: A002 - the API's name
        offset: int = 0,
        cursor: str | None = None,
    ) -> SearchAnswer:
        """Find the ``k`` stored clips nearest to a file not stored (``/v1/search/upload``).

        ``filter``, ``offset`` and ``cursor`` as for :meth:`search`.
        """
        data = _upload_fields(k, metric, label)
        if filter is not None:
            data["filter"] = json.dumps(dict(filter))
        if offset:
            data["offset"] = str(offset)
        if cursor is not None:
            data["cursor"] = cursor
        return self._upload_search(file, skeleton, data)

    def search_segments_by_file(
        self,
        file: FileArg,
        *,
        k: int = 10,
        metric: Metric = "learned",
        label: str | None = None,
        skeleton: FileArg | None = None,
        refine: bool | None = None,
        refine_candidates: int | None = None,
    ) -> SegmentAnswer:
        """Find the ``k`` moments inside stored clips nearest to a file not stored.

        ``/v1/search/upload`` with ``target=segments``, as :meth:`search_segments`.
        """
        data = {**_upload_fields(k, metric, label), "target": "segments"}
        if refine is not None:
            data["refine"] = "true" if refine else "false"
        if refine_candidates is not None:
            data["refine_candidates"] = str(int(refine_candidates))
        return self._upload_search(file, skeleton, data)

    def _upload_search(self, file: FileArg, skeleton: FileArg | None, data: dict[str, str]) -> Any:
        files: dict[str, FileArg] = {"file": file}
        if skeleton is not None:
            files["skeleton"] = skeleton
        return self._json("POST", "/v1/search/upload", files=files, data=data)

    def feedback(
        self,
        query_clip_id: str,
        judgements: Mapping[str, bool],
        *,
        model_version: int | None = None,
    ) -> dict[str, Any]:
        """Judge hits of an answer by a stored clip: ``{hit id: relevant}`` (``POST /v1/feedback``).

        Returns the server's answer: every stored pair with its ``outcome`` (``created``,
        ``replaced``, ``unchanged``) and the three counts.
        """
        items = [{"clip_id": c, "relevant": bool(r)} for c, r in judgements.items()]
        body: dict[str, Any] = {"query_clip_id": query_clip_id, "items": items}
        if model_version is not None:
            body["model_version"] = model_version
        return self._json("POST", "/v1/feedback", json=body)

    def feedback_pairs(
        self, *, clip_id: str | None = None, page_size: int = 500
    ) -> Iterator[dict[str, Any]]:
        """Every stored feedback pair (of one clip), oldest first, page by page."""
        params: dict[str, Any] = {"limit": page_size}
        if clip_id is not None:
            params["clip_id"] = clip_id
        return self._pages("/v1/feedback", params)

    def delete_feedback(self, feedback_id: str) -> None:
        """``DELETE /v1/feedback/{id}``."""
        self.request("DELETE", f"/v1/feedback/{_segment(feedback_id)}", ok=(204,))

    # ------------------------------------------------------------------ models and jobs
    def models(self) -> list[dict[str, Any]]:
        """Every model, newest version first (``GET /v1/models``)."""
        return self._json("GET", "/v1/models")["items"]

    def active_model(self) -> dict[str, Any] | None:
        """Return the active model, or None when search is still Euclidean."""
        try:
            return self._json("GET", "/v1/models/active")
        except ClientError as exc:
            if exc.status == 404:
                return None
            raise

    def retrain(
        self,
        *,
        params: dict[str, Any] | None = None,
        activate: Literal["auto", "always", "never"] = "auto",
        descriptor: str | None = None,
    ) -> dict[str, Any]:
        """Queue a training job (admin); return ``{"job_id", "model_version"}``.

        ``descriptor`` (a name or ``name@version``) is what it trains on; the server's configured
        one by default.
        """
        body: dict[str, Any] = {"activate": activate}
        if params:
            body["params"] = params
        if descriptor is not None:
            body["descriptor"] = descriptor
        return self._json("POST", "/v1/admin/retrain", ok=(202,), json=body)

    def reindex(self, *, descriptor: str | None = None) -> dict[str, Any]:
        """Queue a reindex job (admin); return ``{"job_id", "descriptor", "clips"}``.

        The job recomputes every ready clip's vector of ``descriptor`` (a name or
        ``name@version``; the server's configured one by default) from its stored file; follow
        it with :meth:`wait_for_job`.
        """
        body: dict[str, Any] = {} if descriptor is None else {"descriptor": descriptor}
        return self._json("POST", "/v1/admin/reindex", ok=(202,), json=body)

    def activate(self, version: int) -> dict[str, Any]:
        """Make a ready model the active one (admin; for rollback)."""
        return self._json("POST", f"/v1/admin/models/{_segment(version)}/activate")

    def collect_blobs(self, *, grace_s: float | None = None) -> dict[str, Any]:
        """Delete stored files no live clip references (admin, ``POST /v1/admin/blobs/gc``).

        Parameters
        ----------
        grace_s : float, optional
            Keep files younger than this many seconds (the server's default when None).

        Returns
        -------
        dict
            ``{"checked", "deleted", "bytes_freed", "kept_young"}``.
        """
        params = {} if grace_s is None else {"grace_s": grace_s}
        return self._json("POST", "/v1/admin/blobs/gc", params=params)

    def job(self, job_id: str) -> Job:
        """``GET /v1/jobs/{id}``: one job."""
        return self._json("GET", f"/v1/jobs/{_segment(job_id)}")

    def jobs(
        self, *, kind: str | None = None, status: str | None = None, limit: int = 20
    ) -> list[Job]:
        """List the newest jobs first (``GET /v1/jobs``), optionally of one kind and status."""
        params: dict[str, Any] = {"limit": limit}
        if kind is not None:
            params["kind"] = kind
        if status is not None:
            params["status"] = status
        return self._json("GET", "/v1/jobs", params=params)["items"]

    def wait_for_job(
        self,
        job_id: str,
        *,
        progress: Callable[[Job], None] | None = None,
        poll_s: float = 0.5,
        timeout_s: float | None = None,
    ) -> Job:
        """Poll a job until it ends (``done``, ``failed`` or ``cancelled``).

        Parameters
        ----------
        job_id : str
            The job (``"j_…"``).
        progress : callable (job), optional
            Called with every poll's job (``progress`` 0..1 and ``message`` say where it is).
        poll_s : float
            Seconds between polls.
        timeout_s : float, optional
            Give up after this many seconds (``TimeoutError``; the job goes on).

        Returns
        -------
        Job
            The job as it ended; check ``status`` (a failed job carries ``error``).
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if progress is not None:
                progress(job)
            if job["status"] in JOB_DONE_STATUSES:
                return job
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(
                    f"job {job_id} still {job['status']} after {timeout_s:g} s "
                    f"({job.get('message') or 'no message'})"
                )
            self._sleep(poll_s)
