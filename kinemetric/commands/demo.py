"""``kinemetric demo``: a first search from the clone alone, with no data and no network.

It generates a small labeled library with :mod:`kinemetric.synth` (10 kinds of motion, 6 labeled
BVH clips of each and one unlabeled), uses the server at ``--url`` or starts one
(``kinemetric serve`` in a child process, with the default settings: SQLite and the data folder
``./var``), imports the library, trains the metric, waits for it, shows one search and prints the
page to open. The server it started keeps running until Ctrl-C (``--exit`` stops it at the end).

Only the client talks to the server, so this command belongs to the library's CLI.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from kinemetric.client import Client, ClientError, ServerUnreachable, collect_items
from kinemetric.commands.common import positive_int, server_url
from kinemetric.commands.remote import follow_job, report_training, resolve_admin_token

__all__ = ["register", "write_library"]

N_LABELED = 6
"""Labeled clips per kind; one more of each kind is imported without its label."""

_START_TIMEOUT_S = 120.0


def _out(text: str = "", *, err: bool = False) -> None:
    stream = sys.stderr if err else sys.stdout
    stream.write(text + "\n")
    stream.flush()


def write_library(folder: Path, *, n_labeled: int = N_LABELED, seed: int = 0) -> Path:
    """Write the demo library: BVH files per kind and a manifest (``path,label``).

    Parameters
    ----------
    folder : Path
        Where to write (created); the clips go to ``folder/<kind>/``.
    n_labeled : int
        Labeled clips per kind; one more per kind is listed without a label.
    seed : int
        Seed of :func:`kinemetric.synth.generate_dataset` (the same seed writes the same bytes,
        so a second run imports nothing new).

    Returns
    -------
    Path
        The manifest, ``folder/manifest.csv``.
    """
    from kinemetric.synth import MOTION_KINDS, generate_dataset

    per_kind = n_labeled + 1
    motions = generate_dataset(per_kind, MOTION_KINDS, seed=seed)
    rows = []
    for i, motion in enumerate(motions):
        index = i % per_kind
        rel = Path(motion.kind) / f"{motion.kind}_{index + 1:02d}.bvh"
        path = folder / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(motion.to_bvh(), encoding="utf-8")
        rows.append({"path": rel.as_posix(), "label": motion.kind if index < n_labeled else ""})
    manifest = folder / "manifest.csv"
    with manifest.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=["path", "label"])
        writer.writeheader()
        writer.writerows(rows)
    return manifest


def command_name() -> str:
    """How to type the ``kinemetric`` command that runs this code, from the current folder.

    ``kinemetric`` when it is the one on ``PATH`` (an activated environment), else its path, e.g.
    ``.venv/bin/kinemetric`` after ``make demo`` in the clone.
    """
    script = Path(sys.executable).parent / "kinemetric"
    found = shutil.which("kinemetric")
    if found is not None and Path(found).resolve() == script.resolve():
        return "kinemetric"
    if not script.exists():
        return f"{sys.executable} -m kinemetric.cli"
    relative = os.path.relpath(script)
    return relative if not relative.startswith("..") else str(script)


def _start_server(url: str, log_path: Path) -> subprocess.Popen:
    parts = urlsplit(url)
    host, port = parts.hostname or "127.0.0.1", parts.port or 8000
    cmd = [sys.executable, "-m", "kinemetric.cli", "serve", "--host", host, "--port", str(port)]
    cmd += ["--log-level", "warning"]
    log = log_path.open("w")
    try:
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, text=True)
    finally:
        log.close()


def _wait_until_up(client: Client, proc: subprocess.Popen, log_path: Path) -> str | None:
    try:
        client.wait_until_up(
            timeout_s=_START_TIMEOUT_S, poll_s=0.3, alive=lambda: proc.poll() is None
        )
    except ClientError as exc:
        if proc.poll() is not None:
            return f"the server exited (code {proc.returncode}):\n{log_path.read_text()}"
        return f"{exc.detail} (log: {log_path})"
    return None


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _main_demo(args: argparse.Namespace) -> int:
    folder: Path = args.dir
    folder.mkdir(parents=True, exist_ok=True)
    manifest = write_library(folder, n_labeled=args.per_kind)
    items = collect_items(manifest)
    n_labeled = sum(1 for i in items if i.label)
    _out(
        f"1/5 wrote {len(items)} synthetic BVH clips to {folder} ({n_labeled} labeled in "
        f"{len({i.label for i in items if i.label})} kinds, {len(items) - n_labeled} unlabeled)"
    )
    probe = Client(args.url, retries=0, timeout_s=5.0)
    proc = None
    try:
        version = probe.health().get("version")
        _out(f"2/5 using the server already running at {args.url} (kinemetric {version})")
    except ServerUnreachable:
        log_path = folder / "server.log"
        _out(f"2/5 starting a server on {args.url} (kinemetric serve; log in {log_path})")
        proc = _start_server(args.url, log_path)
        problem = _wait_until_up(probe, proc, log_path)
        if problem:
            _stop(proc)
            _out(f"kinemetric demo: {problem}", err=True)
            return 1
    except ClientError as exc:
        parts = urlsplit(args.url)
        other = (parts.port or 8000) + 1
        _out(
            f"kinemetric demo: {exc.detail}; to run the demo on a port of its own: "
            f"kinemetric demo --url {parts.scheme}://{parts.hostname}:{other} "
            f"(make demo PORT={other})",
            err=True,
        )
        return 1
    finally:
        probe.close()
    try:
        code = _run(args, items, started=proc is not None)
        if proc is not None and code == 0 and not args.exit:
            _out("the server keeps running; Ctrl-C stops it")
            try:
                proc.wait()
            except KeyboardInterrupt:
                _out("stopping the server")
        return code
    finally:
        if proc is not None:
            _stop(proc)


def _run(args: argparse.Namespace, items: list, *, started: bool) -> int:
    from tqdm import tqdm

    token = resolve_admin_token(args.token)
    with Client(args.url, api_key=args.api_key, admin_token=token) as km:
        bar = tqdm(total=len(items), desc="uploading", unit="clip", disable=args.no_progress)
        with bar:
            summary = km.import_items(items, progress=lambda _i, _o: bar.update(1))
        if not summary.ok:
            _out(f"kinemetric demo: {len(summary.failed)} uploads failed:", err=True)
            for path, reason in summary.failed[:5]:
                _out(f"  {path}: {reason}", err=True)
            return 1
        final = km.wait_for_clips(summary.clip_ids)
        failed = [c for c in final.values() if c["status"] == "failed"]
        if failed:
            _out(f"kinemetric demo: {len(failed)} clips failed: {failed[0]['error']}", err=True)
            return 1
        _out(
            f"3/5 imported: {summary.uploaded} new, {summary.skipped} already there; "
            f"{len(final)} clips ready"
        )
        if token is None:
            _out(
                "4/5 no admin token here (pass --token): skipping the training; searches use the "
                "Euclidean metric"
            )
        else:
            queued: dict[str, Any] | None
            try:
                queued = km.retrain()
            except ClientError as exc:
                if exc.status != 409:
                    _out(f"kinemetric demo: retrain refused: {exc}", err=True)
                    return 1
                running = km.jobs(kind="train", status="running") or km.jobs(
                    kind="train", status="queued"
                )
                queued = {"job_id": running[0]["id"]} if running else None
            if queued is not None:
                _out(f"4/5 training the metric (job {queued['job_id']})")
                job = follow_job(km, queued["job_id"], bar=not args.no_progress)
                if report_training(km, job) != 0:
                    return 1
        unlabeled = [c for c in final.values() if not c.get("label")]
        query = next(
            (c for c in unlabeled if c["name"].startswith("kick")),
            unlabeled[0] if unlabeled else next(iter(final.values())),
        )  # the demo's clips may have been labeled since (kinemetric import --label-from-folder)
        answer = km.search(query["id"], k=5)
        which = f"label {query['label']!r}" if query.get("label") else "unlabeled"
        _out(
            f"5/5 the 5 clips nearest to {query['name']!r} ({which}; "
            f"{answer['metric']} metric, model version {answer['model_version']}):"
        )
        for hit in answer["results"]:
            _out(f"      {hit['distance']:8.4f}  {hit.get('label') or '-':<11} {hit['name']}")
    base = args.url.rstrip("/")
    _out("")
    _out(f"open {base}/ui/ to search by example (and {base}/docs for the HTTP API)")
    _out(f"try:  {command_name()} search {query['id']} --url {base}")
    if not started:
        _out("(the server was already running; it keeps running)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kinemetric demo`` to the CLI.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``kinemetric`` subcommand table.
    """
    parser = subparsers.add_parser(
        "demo",
        help="generate a sample library, start a server, import, train and search",
        description="A first search with no data and no network: write 70 synthetic BVH clips "
        "(10 kinds, 6 labeled and 1 unlabeled each), start a server on --url unless one "
        "answers there, import them, train the metric, show a search and print the page to "
        "open. A server it started keeps running until Ctrl-C (--exit stops it).",
    )
    parser.add_argument(
        "--url",
        type=server_url,
        default="http://127.0.0.1:8000",
        help="server (default http://127.0.0.1:8000)",
    )
    parser.add_argument(
        "--dir", type=Path, default=Path("var/demo"), help="where the clips go (var/demo)"
    )
    parser.add_argument(
        "--per-kind",
        type=positive_int,
        default=N_LABELED,
        help=f"labeled clips per kind ({N_LABELED})",
    )
    parser.add_argument("--token", help="admin token of an already running server")
    parser.add_argument("--api-key", help="X-API-Key of an already running server")
    parser.add_argument("--exit", action="store_true", help="stop the server at the end")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=_main_demo)
