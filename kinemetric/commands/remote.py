"""``kinemetric search``, ``retrain``, ``reindex``, ``jobs``, ``models``: commands on a server.

They talk to the server through :class:`kinemetric.client.Client` only, so they belong to the
library's CLI. The server is ``--url`` (default ``$KINEMETRIC_URL``, else
``http://127.0.0.1:8000``); the admin token is ``--token``, else ``$KINEMETRIC_ADMIN_TOKEN``,
else the ``admin_token`` file that ``kinemetric serve`` writes in its data folder
(``$KINEMETRIC_DATA_DIR``, by default ``./var``), so on the machine running the server
``kinemetric retrain --wait`` needs no flag at all.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from kinemetric.client import MOTION_EXTENSIONS, Client, ClientError, Job
from kinemetric.commands.common import nearby_skeleton, positive_int, seconds, server_url, time_s
from kinemetric.errors import KinemetricError

__all__ = [
    "DEFAULT_URL",
    "add_connection_args",
    "follow_job",
    "make_client",
    "report_training",
    "register",
    "resolve_admin_token",
]

DEFAULT_URL = "http://127.0.0.1:8000"


def _out(text: str = "", *, err: bool = False) -> None:
    stream = sys.stderr if err else sys.stdout
    stream.write(text + "\n")
    stream.flush()


def add_connection_args(parser: argparse.ArgumentParser, *, admin: bool = False) -> None:
    """Add ``--url``, ``--api-key``, ``--timeout`` (and ``--token`` when ``admin``).

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The subcommand's parser.
    admin : bool
        Whether the command makes admin calls.
    """
    parser.add_argument(
        "--url",
        type=server_url,
        default=os.environ.get("KINEMETRIC_URL", DEFAULT_URL),
        help=f"server base URL (default $KINEMETRIC_URL, else {DEFAULT_URL})",
    )
    parser.add_argument(
        "--api-key",
        default=os.environ.get("KINEMETRIC_API_KEY"),
        help="X-API-Key, when the server requires one (default $KINEMETRIC_API_KEY)",
    )
    parser.add_argument("--timeout", type=seconds, default=120.0, help="seconds per request")
    if admin:
        parser.add_argument(
            "--token",
            help="admin token (default $KINEMETRIC_ADMIN_TOKEN, else the admin_token file in "
            "$KINEMETRIC_DATA_DIR, default ./var)",
        )


def resolve_admin_token(given: str | None) -> str | None:
    """Find the admin token: the flag, ``$KINEMETRIC_ADMIN_TOKEN``, or the generated file.

    Parameters
    ----------
    given : str or None
        The value of ``--token``.

    Returns
    -------
    str or None
        The token, or None when none is found.
    """
    if given:
        return given
    env = os.environ.get("KINEMETRIC_ADMIN_TOKEN", "").strip()
    if env:
        return env
    path = Path(os.environ.get("KINEMETRIC_DATA_DIR", "var")) / "admin_token"
    try:
        return path.read_text(encoding="utf-8").strip() or None
    except OSError:
        return None


def make_client(args: argparse.Namespace) -> Client:
    """Build the client of a subcommand from its connection flags."""
    token = resolve_admin_token(getattr(args, "token", None)) if hasattr(args, "token") else None
    return Client(args.url, api_key=args.api_key, admin_token=token, timeout_s=args.timeout)


def follow_job(client: Client, job_id: str, *, bar: bool = True, poll_s: float = 0.5) -> Job:
    """Wait for a job, drawing its progress and message as a progress bar on stderr.

    Parameters
    ----------
    client : Client
        The server's client.
    job_id : str
        The job.
    bar : bool
        Draw the bar (tqdm); False prints nothing.
    poll_s : float
        Seconds between polls.

    Returns
    -------
    Job
        The job as it ended.
    """
    from tqdm import tqdm

    with tqdm(
        total=100, desc=job_id, disable=not bar, bar_format="{percentage:3.0f}%|{bar:24}| {desc}"
    ) as progress:

        def show(job: Job) -> None:
            progress.n = round(100 * float(job.get("progress") or 0.0))
            message = job.get("message") or ""
            progress.set_description_str(f"{job_id} {job['status']}: {message}"[:90], refresh=False)
            progress.refresh()

        return client.wait_for_job(job_id, progress=show, poll_s=poll_s)


def _fail(command: str, exc: Exception) -> int:
    _out(f"kinemetric {command}: {exc}", err=True)
    return 1


def _table(rows: list[list[str]], header: list[str]) -> None:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    for row in [header, *rows]:
        _out("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip())


# -------------------------------------------------------------------------------- search
def _hit_row(rank: int, hit: Mapping[str, Any], segments: bool) -> list[str]:
    """One line of the search table; a segment hit shows its time range."""
    times = [f"{hit['start_s']:.2f}", f"{hit['end_s']:.2f}"] if segments else []
    return [str(rank), f"{hit['distance']:.4f}", hit.get("label") or "-", hit["name"], *times,
            hit["clip_id"]]  # fmt: skip


def _main_search(args: argparse.Namespace) -> int:
    query = Path(args.query)
    skeleton = args.skeleton
    if query.is_file() and skeleton is None and _is_amc(query):
        skeleton = nearby_skeleton(query)
        if skeleton is None:
            _out(
                f"kinemetric search: {query} is an AMC file and no ASF was found beside it: "
                "pass its skeleton with --skeleton ASF",
                err=True,
            )
            return 2
        _out(f"skeleton: {skeleton} (found beside the AMC; --skeleton to choose)", err=True)
    ranged = args.start is not None or args.end is not None
    if ranged and (args.start is None or args.end is None):
        _out("kinemetric search: --start and --end go together", err=True)
        return 2
    if ranged and (not args.segments or query.is_file()):
        _out(
            "kinemetric search: --start/--end take a time range of a stored clip with "
            "--segments (kinemetric search c_… --segments --start 12 --end 16)",
            err=True,
        )
        return 2
    if args.refine and not args.segments:
        _out("kinemetric search: --refine goes with --segments", err=True)
        return 2
    if args.refine_candidates is not None and not args.refine:
        _out("kinemetric search: --refine-candidates goes with --refine", err=True)
        return 2
    common = {"k": args.k, "metric": args.metric, "label": args.label}
    refine = True if args.refine else None  # None: the server's default
    if args.refine:
        common["refine_candidates"] = args.refine_candidates
    answer: Any
    try:
        with make_client(args) as client:
            if query.is_file() and args.segments:
                answer = client.search_segments_by_file(
                    query, skeleton=skeleton, refine=refine, **common
                )
            elif query.is_file():
                answer = client.search_by_file(query, skeleton=skeleton, **common)
            elif query.is_dir():
                _out(f"kinemetric search: {args.query!r} is a folder: give one motion file, "
                     "or a clip id (c_…) or name", err=True)  # fmt: skip
                return 2
            elif query.suffix.lower() in MOTION_EXTENSIONS or "/" in args.query:
                _out(f"kinemetric search: no file {args.query!r} (a stored clip is searched by "
                     "its id, c_…, or its name)", err=True)  # fmt: skip
                return 2
            else:  # a stored clip: its id, else its name (404 / 422 listing the candidates)
                if args.skeleton is not None:
                    _out("kinemetric search: --skeleton goes with a query FILE", err=True)
                    return 2
                by = {"clip_id" if args.query.startswith("c_") else "clip_name": args.query}
                if args.segments:
                    answer = client.search_segments(
                        **by, start_s=args.start, end_s=args.end, refine=refine, **common
                    )
                elif "clip_id" in by:
                    answer = client.search(args.query, **common)
                else:
                    answer = client.search_by_name(args.query, **common)
    except (ClientError, OSError, ValueError) as exc:
        return _fail("search", exc)
    if args.json:
        _out(json.dumps(answer, indent=2))
        return 0
    version = answer["model_version"]
    what = "moments" if args.segments else "clips"
    _out(
        f"{len(answer['results'])} nearest {what}, metric {answer['metric']}, "
        f"model version {version if version is not None else 'none (no model trained yet)'}"
    )
    rows = [_hit_row(i, hit, args.segments) for i, hit in enumerate(answer["results"], start=1)]
    if rows:
        times = ["from s", "to s"] if args.segments else []
        _table(rows, ["#", "distance", "label", "name", *times, "clip"])
    missing = answer.get("clips_without_windows") if args.segments else None
    if missing:
        _out(f"({missing} clip(s) have no windows yet and were not searched: "
             "kinemetric reindex computes them)")  # fmt: skip
    return 0


def _is_amc(path: Path) -> bool:
    """Whether a query file is an AMC (by content, as the server decides; else by extension)."""
    from kinemetric.io import sniff_format

    try:
        with path.open("rb") as fh:
            head = fh.read(1 << 16)
        return sniff_format(head, path=str(path)) == "amc"
    except (OSError, KinemetricError):  # unreadable or unknown: the server's answer says why
        return path.suffix.lower() == ".amc"


# ------------------------------------------------------------------------------- retrain
def _main_retrain(args: argparse.Namespace) -> int:
    params: dict[str, Any] | None = None
    if args.params:
        try:
            params = json.loads(args.params)
        except ValueError as exc:
            _out(f"kinemetric retrain: --params is not JSON: {exc}", err=True)
            return 2
        if not isinstance(params, dict):
            _out("kinemetric retrain: --params must be a JSON object", err=True)
            return 2
    with make_client(args) as client:
        if client.admin_token is None:
            _out(
                "kinemetric retrain: no admin token: pass --token, set KINEMETRIC_ADMIN_TOKEN, "
                "or run where the server's data folder is (its admin_token file)",
                err=True,
            )
            return 2
        try:
            queued = client.retrain(
                params=params, activate=args.activate, descriptor=args.descriptor
            )
            _out(
                f"training queued: job {queued['job_id']}, model version {queued['model_version']}"
            )
            if not args.wait:
                return 0
            job = follow_job(client, queued["job_id"], bar=not args.no_progress)
            return report_training(client, job)
        except (ClientError, TimeoutError) as exc:
            return _fail("retrain", exc)


def _main_reindex(args: argparse.Namespace) -> int:
    with make_client(args) as client:
        if client.admin_token is None:
            _out(
                "kinemetric reindex: no admin token: pass --token, set KINEMETRIC_ADMIN_TOKEN, "
                "or run where the server's data folder is (its admin_token file)",
                err=True,
            )
            return 2
        try:
            queued = client.reindex(descriptor=args.descriptor)
            _out(
                f"reindex queued: job {queued['job_id']}, {queued['clips']} clip(s) to compute "
                f"for {queued['descriptor']}"
            )
            if not args.wait:
                return 0
            job = follow_job(client, queued["job_id"], bar=not args.no_progress)
        except (ClientError, TimeoutError) as exc:
            return _fail("reindex", exc)
    if job["status"] != "done":
        _out(f"reindex {job['status']}: {job.get('error') or 'no error recorded'}", err=True)
        return 1
    _out(f"reindex done: {job.get('message') or ''}")
    return 0


def report_training(client: Client, job: Job) -> int:
    """Print how a train job ended, with its model's note; return the exit code."""
    if job["status"] != "done":
        _out(f"training {job['status']}: {job.get('error') or 'no error recorded'}", err=True)
        return 1
    version = job.get("model_version")
    model = next((m for m in client.models() if m["version"] == version), None)
    note = model.get("activation_note") if model else None
    _out(f"training done: model version {version}" + (f"; {note}" if note else ""))
    return 0


# ---------------------------------------------------------------------------------- jobs
def _main_jobs(args: argparse.Namespace) -> int:
    try:
        with make_client(args) as client:
            if args.job_id:
                if args.wait:
                    job = follow_job(client, args.job_id, bar=not args.no_progress)
                else:
                    job = client.job(args.job_id)
                jobs = [job]
            else:
                jobs = client.jobs(kind=args.kind, status=args.status, limit=args.limit)
    except (ClientError, TimeoutError, ValueError) as exc:
        return _fail("jobs", exc)
    if args.json:
        _out(json.dumps(jobs if not args.job_id else jobs[0], indent=2))
        return 0
    if not jobs:
        _out("no jobs")
        return 0
    rows = []
    for job in jobs:
        what = job.get("error") if job["status"] == "failed" else job.get("message")
        target = job.get("clip_id") or (
            f"model {job['model_version']}" if job.get("model_version") is not None else ""
        )
        if job.get("trigger"):  # who queued a training: admin, reindex or auto
            target = f"{target} ({job['trigger']})".strip()
        rows.append(
            [
                job["id"],
                job["kind"],
                job["status"],
                f"{100 * float(job.get('progress') or 0):.0f}%",
                target,
                str(job.get("created_at", ""))[:19],
                (what or "")[:70],
            ]
        )
    _table(rows, ["job", "kind", "status", "done", "for", "created", "message"])
    return 0 if not args.job_id or jobs[0]["status"] != "failed" else 1


# -------------------------------------------------------------------------------- models
def _score(metrics: dict[str, Any] | None, key: str) -> str:
    block = (metrics or {}).get(key) or {}
    value = block.get("r_precision")
    return f"{value:.3f}" if isinstance(value, int | float) else "-"


def _versus_active(report: dict[str, Any] | None) -> str:
    """``"-0.003±0.011 tie"``: the paired difference with the active model, ± 2 se, or ``-``."""
    validation = (report or {}).get("validation") or {}
    paired = validation.get("new_minus_active")
    if not paired:
        return "-"
    se = paired.get("se")
    band = "" if se is None else f"±{paired['tie_se'] * se:.3f}"
    return f"{paired['mean']:+.3f}{band} {paired['verdict']} (v{validation.get('active_version')})"


def _main_models(args: argparse.Namespace) -> int:
    try:
        with make_client(args) as client:
            models = client.models()
    except ClientError as exc:
        return _fail("models", exc)
    if args.json:
        _out(json.dumps(models, indent=2))
        return 0
    if not models:
        _out("no models yet: search uses the Euclidean metric (kinemetric retrain --wait)")
        return 0
    rows = [
        [
            str(m["version"]),
            m["status"] + (" *" if m.get("active") else ""),
            str(m.get("descriptor") or "-"),
            _score(m.get("metrics"), "validation"),
            _score(m.get("metrics"), "euclidean_baseline"),
            _versus_active(m.get("report")),
            f"{m.get('n_labeled') or 0}/{m.get('n_unlabeled') or 0}/{m.get('n_classes') or 0}",
            str(m.get("created_at", ""))[:19],
            (m.get("error") or m.get("activation_note") or "")[:70],
        ]
        for m in models
    ]
    _table(
        rows,
        [
            "version",
            "status",
            "descriptor",
            "R-prec",
            "Euclid",
            "vs active",
            "lab/unl/cls",
            "created",
            "note",
        ],
    )
    _out(
        "(* active; R-prec: validation R-precision on held-back clips, Euclid: the Euclidean "
        "baseline's; vs active: paired difference with the then active model's configuration "
        "on the same queries, ± 2 standard errors, and the verdict)"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``search``, ``retrain``, ``reindex``, ``jobs`` and ``models`` to the CLI.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``kinemetric`` subcommand table.
    """
    search = subparsers.add_parser(
        "search",
        help="the clips nearest to a stored clip or to a file, on a running server",
        description="Ask a running server for the k clips nearest to QUERY: a stored clip's id "
        "(c_…) or name, or a motion file (not stored; an AMC's ASF is looked for beside it). "
        "With --segments, the k moments inside stored clips (long takes) nearest to it, as time "
        "ranges.",
    )
    search.add_argument("query", metavar="CLIP_ID|NAME|FILE")
    search.add_argument("-k", type=positive_int, default=10, help="how many clips (default 10)")
    search.add_argument("--metric", choices=("learned", "euclidean"), default="learned")
    search.add_argument("--label", help="only clips with this label")
    search.add_argument("--skeleton", type=Path, help="the ASF of an AMC query file")
    search.add_argument(
        "--segments",
        action="store_true",
        help="find moments inside long takes (time ranges) instead of whole clips",
    )
    search.add_argument(
        "--start", type=time_s, metavar="S", help="with --segments: query this range of the clip"
    )
    search.add_argument("--end", type=time_s, metavar="S", help="the range's end, in seconds")
    search.add_argument(
        "--refine",
        action="store_true",
        help="with --segments: refine the best moments' ranges from their clips' frames (slower)",
    )
    search.add_argument(
        "--refine-candidates",
        type=int,
        metavar="N",
        help="with --refine: how many of the best moments are refined (1..50; server default 20)",
    )
    search.add_argument("--json", action="store_true", help="print the server's answer")
    add_connection_args(search)
    search.set_defaults(func=_main_search)

    retrain = subparsers.add_parser(
        "retrain",
        help="train the metric on the server's clips (admin)",
        description="Queue a training job on a running server; with --wait, follow it with a "
        "progress bar and report the model it made. Exit 1 when it fails.",
    )
    retrain.add_argument("--wait", action="store_true", help="wait until the job ends")
    retrain.add_argument("--activate", choices=("auto", "always", "never"), default="auto")
    retrain.add_argument(
        "--params", help="JSON object of training parameters, e.g. '{\"beta_g\": 0.1}'"
    )
    retrain.add_argument(
        "--descriptor",
        help="the clip descriptor to train on (default: the server's configured one)",
    )
    retrain.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_connection_args(retrain, admin=True)
    retrain.set_defaults(func=_main_retrain)

    reindex = subparsers.add_parser(
        "reindex",
        help="recompute every clip's vector for a clip descriptor (admin)",
        description="Queue a reindex job on a running server: every ready clip's vector of the "
        "descriptor is computed from its stored file, while searches keep answering; when it "
        "ends, a training on the new vectors is queued. With --wait, follow it with a progress "
        "bar. Exit 1 when it fails.",
    )
    reindex.add_argument(
        "--descriptor", help="a name (motion, vgpd) or name@version; default: the server's"
    )
    reindex.add_argument("--wait", action="store_true", help="wait until the job ends")
    reindex.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_connection_args(reindex, admin=True)
    reindex.set_defaults(func=_main_reindex)

    jobs = subparsers.add_parser(
        "jobs",
        help="the server's newest jobs, or one job",
        description="List the newest jobs of a running server, or show (and with --wait, follow) "
        "one job.",
    )
    jobs.add_argument("job_id", nargs="?", metavar="JOB_ID")
    jobs.add_argument("--kind", help="only jobs of this kind (ingest, train, reindex)")
    jobs.add_argument("--status", help="only jobs in this status (queued, running, done, failed)")
    jobs.add_argument(
        "--limit", type=positive_int, default=20, help="at most this many (default 20)"
    )
    jobs.add_argument("--wait", action="store_true", help="with JOB_ID: follow it until it ends")
    jobs.add_argument("--no-progress", action="store_true", help="no progress bar")
    jobs.add_argument("--json", action="store_true", help="print the server's answer")
    add_connection_args(jobs)
    jobs.set_defaults(func=_main_jobs)

    models = subparsers.add_parser(
        "models",
        help="the server's trained models and which one is active",
        description="List every model of a running server, newest first, with its validation "
        "R-precision beside the Euclidean baseline's.",
    )
    models.add_argument("--json", action="store_true", help="print the server's answer")
    add_connection_args(models)
    models.set_defaults(func=_main_models)
