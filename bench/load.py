"""Load test: concurrent uploaders and searchers against a real uvicorn, with retrains midway.

Run ``.venv/bin/python -m bench.load`` (``--help`` for the options; the defaults are the figures
of docs/RELIABILITY.md "## Load"). It creates a fresh Postgres database (or a SQLite file with
``--sqlite``), migrates it, starts ``uvicorn service.api.app:app`` on 127.0.0.1 and ``--workers``
separate ``python -m worker`` processes, then

1. uploads ``--seed-clips`` labeled clips and waits until they are ready (the search queries);
2. runs ``--uploaders`` threads, each uploading ``--clips-per-uploader`` distinct clips
   (procedural motions of :mod:`kinemetric.synth` exported to BVH, one seed per clip, every
   ``--label-every``-th clip labeled with its kind), and ``--searchers`` threads searching by a
   random seed clip for ``--duration`` seconds;
3. asks for ``--retrains`` trainings (``activate: always``) spread over the search period, each
   followed to its end;
4. waits until every accepted clip is ``ready`` or ``failed``, stops everything and checks the
   invariants: no 5xx, no lost upload (every 202 ends ready or failed, and exactly one live clip
   per accepted id), no failed query during a retrain, every answer names one model version that
   was active while the request ran (from the models' activation times in the database), and the
   version each searcher sees never goes down.

Everything is bounded: clip count, search duration, a deadline on every wait, loopback only.
The printed JSON holds the counts and the p50/p99 latencies of uploads and searches.
:func:`run_load` is the same code at any size; ``tests/reliability/test_load_smoke.py`` runs a
small one in CI. :class:`Deployment` (server and worker processes) is shared with the crash
tests.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from kinemetric.client import Client, ClientError, ServerUnreachable
from tests.harness import (
    PG_ADMIN_URL,
    Deployment,
    PostgresDatabase,
    synthetic_clip,
    upload,
)

#: Slack allowed between a model's activation time (taken before its commit) and the answers.
ACTIVATION_SLACK_S = 2.0


def wait_settled(client: Client, clip_ids: Sequence[str], *, timeout_s: float) -> dict[str, str]:
    """Poll until every clip is ``ready`` or ``failed`` (or the deadline); return the statuses.

    A clip the server cannot answer for has the status ``"http <code>"``.
    """
    statuses: dict[str, str] = {}
    deadline = time.monotonic() + timeout_s
    pending = set(clip_ids)
    while pending and time.monotonic() < deadline:
        for clip_id in list(pending):
            try:
                statuses[clip_id] = client.clip(clip_id)["status"]
            except ClientError as exc:
                statuses[clip_id] = f"http {exc.status}"
            if statuses[clip_id] in ("ready", "failed"):
                pending.discard(clip_id)
        if pending:
            time.sleep(0.25)
    return statuses


def timed(call: Callable[[], Any]) -> tuple[Sample, Any]:
    """Run one client call; return its :class:`Sample` and its answer (or the exception).

    A success counts as status 200 (202 for a new clip, judged by the caller); a refusal is
    its HTTP status, and no answer at all is status 0.
    """
    t0 = time.time()
    try:
        answer = call()
    except ServerUnreachable as exc:
        return Sample(t0, time.time(), 0), exc
    except ClientError as exc:
        return Sample(t0, time.time(), exc.status or 0), exc
    return Sample(t0, time.time(), 200), answer


@dataclass
class LoadConfig:
    """Size of one load run."""

    uploaders: int = 16
    clips_per_uploader: int = 50
    searchers: int = 8
    duration_s: float = 60.0
    retrains: int = 2
    workers: int = 2
    seed_clips: int = 40
    label_every: int = 2
    settle_timeout_s: float = 600.0


@dataclass
class Sample:
    """One request as a client saw it."""

    t0: float  # wall-clock seconds (time.time) at send
    t1: float  # at answer
    status: int  # 0: no answer (transport error)
    version: int | None = None
    metric: str | None = None


@dataclass
class LoadReport:
    """What a load run measured; :attr:`violations` lists every broken invariant."""

    config: dict[str, Any]
    database: str
    requests: int = 0
    uploads: int = 0
    accepted: int = 0
    duplicates: int = 0
    searches: int = 0
    errors: int = 0
    status_5xx: int = 0
    lost_uploads: int = 0
    failed_clips: int = 0
    failed_queries_during_retrain: int = 0
    searches_during_retrain: int = 0
    versions_seen: list[int | None] = field(default_factory=list)
    retrains: list[dict[str, Any]] = field(default_factory=list)
    upload_p50_ms: float = 0.0
    upload_p99_ms: float = 0.0
    search_p50_ms: float = 0.0
    search_p99_ms: float = 0.0
    search_max_ms: float = 0.0
    failed_searches_at_s: list[float] = field(default_factory=list)
    activations_at_s: dict[int, float] = field(default_factory=dict)
    search_rate_per_s: float = 0.0
    upload_rate_per_s: float = 0.0
    wall_s: float = 0.0
    settle_s: float = 0.0
    violations: list[str] = field(default_factory=list)


def _percentile_ms(samples: list[Sample], q: float) -> float:
    ok = [s.t1 - s.t0 for s in samples if s.status and s.status < 500]
    return round(float(np.percentile(ok, q)) * 1000, 1) if ok else float("nan")


def _activation_history(database_url: str) -> list[tuple[int, float]]:
    """``(version, activated_at epoch seconds)`` of every model ever activated, in order."""
    from sqlalchemy import text

    from service.core.db.engine import make_engine

    engine = make_engine(database_url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                text("SELECT version, activated_at FROM model WHERE activated_at IS NOT NULL")
            ).all()
    finally:
        engine.dispose()
    out = []
    for version, at in rows:
        if isinstance(at, str):
            at = datetime.fromisoformat(at)
        if at.tzinfo is None:
            at = at.replace(tzinfo=UTC)
        out.append((int(version), at.timestamp()))
    return sorted(out, key=lambda x: x[1])


# complexity: the scenario's steps 1-4 of the module docstring, read top to bottom
def run_load(deployment: Deployment, config: LoadConfig) -> LoadReport:  # noqa: C901
    """Run one load test against a migrated, not yet started deployment; stop it at the end.

    Parameters
    ----------
    deployment : Deployment
        Database and data folder (the API and workers are started here).
    config : LoadConfig
        Sizes and durations.

    Returns
    -------
    LoadReport
        Counts, latencies and the invariants that failed (empty ``violations``: all held).
    """
    report = LoadReport(config=asdict(config), database=deployment.database_url.split(":")[0])
    started = time.monotonic()
    deployment.start_api()
    for w in range(config.workers):
        deployment.start_worker(f"load-worker-{w}")
    n_total = config.uploaders * config.clips_per_uploader
    with ThreadPoolExecutor(max_workers=2) as pool:  # BVH export is CPU work: done up front
        clips = list(
            pool.map(
                lambda i: synthetic_clip(i, label_every=config.label_every),
                range(config.seed_clips + n_total),
            )
        )
    seed, rest = clips[: config.seed_clips], clips[config.seed_clips :]

    with deployment.client(retries=3) as client:
        seed_ids = [
            upload(client, name, data, name.split("_")[0])["id"]  # every seed clip labeled
            for name, data, _label in seed
        ]
        seed_status = wait_settled(client, seed_ids, timeout_s=config.settle_timeout_s)
        queries = [c for c in seed_ids if seed_status.get(c) == "ready"]
        if not queries:
            raise RuntimeError(f"no seed clip became ready: {seed_status}")

    stop = threading.Event()
    lock = threading.Lock()
    uploads: list[Sample] = []
    searches: list[list[Sample]] = [[] for _ in range(config.searchers)]
    accepted: list[str] = []
    failures: list[str] = []

    def uploader(u: int) -> None:
        mine = rest[u * config.clips_per_uploader : (u + 1) * config.clips_per_uploader]
        with deployment.client(timeout_s=120) as c:
            for name, data, label in mine:
                sample, answer = timed(partial(upload, c, name, data, label))
                with lock:
                    uploads.append(sample)
                    if isinstance(answer, ClientError):
                        failures.append(f"upload {name}: {answer}")
                    elif answer.get("duplicate"):
                        report.duplicates += 1
                    else:
                        sample.status = 202
                        accepted.append(answer["id"])

    def searcher(s: int) -> None:
        rng = random.Random(s)
        with deployment.client() as c:
            while not stop.is_set():
                query = rng.choice(queries)
                sample, answer = timed(partial(c.search, query, k=10))
                if isinstance(answer, ClientError):
                    with lock:
                        failures.append(f"search: {answer}")
                else:
                    sample.version, sample.metric = answer["model_version"], answer["metric"]
                searches[s].append(sample)

    def retrainer() -> None:
        gap = config.duration_s / (config.retrains + 1)
        with deployment.client() as c:
            for n in range(config.retrains):
                if stop.wait(gap if n == 0 else max(0.0, gap - report.retrains[-1]["train_s"])):
                    return
                t0 = time.time()
                try:
                    queued = c.retrain(activate="always")
                except ClientError as exc:
                    with lock:
                        failures.append(f"retrain: {exc}")
                    report.retrains.append({"status": exc.status, "train_s": 0.0})
                    continue
                job_id, version = queued["job_id"], queued["model_version"]
                try:
                    job = c.wait_for_job(job_id, poll_s=0.2, timeout_s=config.settle_timeout_s)
                except TimeoutError:
                    job = c.job(job_id)
                report.retrains.append(
                    {
                        "version": version,
                        "job_status": job["status"],
                        "error": job.get("error"),
                        "t0": t0,
                        "t1": time.time(),
                        "train_s": round(time.time() - t0, 2),
                    }
                )

    t_load = time.time()
    threads = [threading.Thread(target=searcher, args=(s,)) for s in range(config.searchers)]
    threads.append(threading.Thread(target=retrainer))
    for t in threads:
        t.start()
    with ThreadPoolExecutor(max_workers=config.uploaders) as pool:
        list(pool.map(uploader, range(config.uploaders)))
    t_uploaded = time.time()
    remaining = config.duration_s - (time.time() - t_load)
    if remaining > 0:
        time.sleep(remaining)
    # Searches go on until the retrains have finished (bounded by their own deadline).
    while (
        threads[-1].is_alive()
        and time.time() - t_load < config.duration_s + config.settle_timeout_s
    ):
        time.sleep(0.2)
    time.sleep(1.0)  # answers under the last model, too
    stop.set()
    for t in threads:
        t.join(timeout=120)
    t_end = time.time()

    settle_start = time.monotonic()
    with deployment.client(retries=3) as client:
        final = wait_settled(client, accepted, timeout_s=config.settle_timeout_s)
        listed: dict[str, int] = {}
        for item in client.clips(page_size=1000):
            listed[item["id"]] = listed.get(item["id"], 0) + 1
    report.settle_s = round(time.monotonic() - settle_start, 1)
    history = _activation_history(deployment.database_url)
    deployment.close()
    report.wall_s = round(time.monotonic() - started, 1)

    # ------------------------------------------------------------------------- the figures
    all_searches = [s for per in searches for s in per]
    everything = uploads + all_searches
    report.uploads, report.searches = len(uploads), len(all_searches)
    report.requests = len(everything) + len(seed) + len(report.retrains)
    report.accepted = len(accepted)
    report.errors = len(failures)
    report.status_5xx = sum(1 for s in everything if s.status >= 500)
    report.lost_uploads = sum(1 for c in accepted if final.get(c) not in ("ready", "failed"))
    report.failed_clips = sum(1 for c in accepted if final.get(c) == "failed")
    report.upload_p50_ms, report.upload_p99_ms = (
        _percentile_ms(uploads, 50),
        _percentile_ms(uploads, 99),
    )
    report.search_p50_ms, report.search_p99_ms = (
        _percentile_ms(all_searches, 50),
        _percentile_ms(all_searches, 99),
    )
    ok_searches = [s.t1 - s.t0 for s in all_searches if s.status == 200]
    report.search_max_ms = round(max(ok_searches, default=0.0) * 1000, 1)
    report.failed_searches_at_s = [
        round(s.t0 - t_load, 1) for s in all_searches if s.status != 200
    ][:50]
    report.activations_at_s = {ver: round(at - t_load, 1) for ver, at in history}
    report.search_rate_per_s = round(len(all_searches) / max(t_end - t_load, 1e-9), 1)
    report.upload_rate_per_s = round(len(uploads) / max(t_uploaded - t_load, 1e-9), 1)
    windows = [(r["t0"], r["t1"]) for r in report.retrains if "t0" in r]
    during = [s for s in all_searches if any(s.t1 >= a and s.t0 <= b for a, b in windows)]
    report.searches_during_retrain = len(during)
    report.failed_queries_during_retrain = sum(1 for s in during if s.status != 200)
    report.versions_seen = sorted(
        {s.version for s in all_searches if s.status == 200}, key=lambda v: (v is not None, v or 0)
    )

    v = report.violations
    if failures:
        v.append(f"{len(failures)} failed requests, first: {failures[:3]}")
    if report.status_5xx:
        v.append(f"{report.status_5xx} answers were 5xx")
    if report.lost_uploads:
        stuck = {c: final.get(c) for c in accepted if final.get(c) not in ("ready", "failed")}
        v.append(f"{report.lost_uploads} accepted clips never settled: {list(stuck.items())[:5]}")
    if len(set(accepted)) != len(accepted):
        v.append("one clip id was answered 202 twice")
    missing = [c for c in accepted if listed.get(c) != 1]
    if missing:
        v.append(f"{len(missing)} accepted clips are not listed exactly once: {missing[:5]}")
    if report.failed_queries_during_retrain:
        v.append(f"{report.failed_queries_during_retrain} searches failed during a retrain")
    for r in report.retrains:
        if r.get("job_status") != "done":
            v.append(f"a retrain did not finish: {r}")
    v.extend(_version_violations(searches, history))
    return report


def _version_violations(
    searches: list[list[Sample]], history: list[tuple[int, float]]
) -> list[str]:
    """Check every answer's model version against the activation history and per searcher."""
    problems = []
    first_activation = history[0][1] if history else float("inf")
    for n, per in enumerate(searches):
        last = 0
        for s in per:
            if s.status != 200:
                continue
            if s.version is None:
                if s.metric != "euclidean":
                    problems.append(f"searcher {n}: no model version but metric {s.metric!r}")
                elif s.t0 > first_activation + ACTIVATION_SLACK_S:
                    problems.append(f"searcher {n}: euclidean answer after model activation")
                if last:
                    problems.append(f"searcher {n}: version went from {last} back to none")
                continue
            if s.version < last:
                problems.append(f"searcher {n}: version went from {last} back to {s.version}")
            last = max(last, s.version)
            spans = [
                (at, history[i + 1][1] if i + 1 < len(history) else float("inf"))
                for i, (ver, at) in enumerate(history)
                if ver == s.version
            ]
            if not any(
                a - ACTIVATION_SLACK_S <= s.t1 and s.t0 <= b + ACTIVATION_SLACK_S for a, b in spans
            ):
                problems.append(
                    f"searcher {n}: answer named version {s.version}, not active between "
                    f"{s.t0:.3f} and {s.t1:.3f} (history {history})"
                )
    return problems[:20]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the load test and print its report as JSON; exit 1 when an invariant failed."""
    import tempfile

    d = LoadConfig()
    parser = argparse.ArgumentParser(
        prog="python -m bench.load", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--uploaders", type=int, default=d.uploaders)
    parser.add_argument("--clips-per-uploader", type=int, default=d.clips_per_uploader)
    parser.add_argument("--searchers", type=int, default=d.searchers)
    parser.add_argument("--duration", type=float, default=d.duration_s, help="search seconds")
    parser.add_argument("--retrains", type=int, default=d.retrains)
    parser.add_argument("--workers", type=int, default=d.workers, help="worker processes")
    parser.add_argument("--seed-clips", type=int, default=d.seed_clips)
    parser.add_argument("--sqlite", action="store_true", help="SQLite instead of Postgres")
    parser.add_argument("--pg-admin-url", default=PG_ADMIN_URL)
    parser.add_argument("--json", type=Path, help="also write the report here")
    args = parser.parse_args(argv)
    config = LoadConfig(
        uploaders=args.uploaders,
        clips_per_uploader=args.clips_per_uploader,
        searchers=args.searchers,
        duration_s=args.duration,
        retrains=args.retrains,
        workers=args.workers,
        seed_clips=args.seed_clips,
    )
    with tempfile.TemporaryDirectory(prefix="kinemetric-load-") as tmp:
        if args.sqlite:
            url = f"sqlite:///{Path(tmp) / 'k.db'}"
            report = _run(Path(tmp), url, config)
        else:
            with PostgresDatabase(args.pg_admin_url, prefix="kinemetric_load") as url:
                report = _run(Path(tmp), url, config)
    doc = asdict(report) | {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}",
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }
    text = json.dumps(doc, indent=1, default=str)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 1 if report.violations else 0


def _run(workdir: Path, url: str, config: LoadConfig) -> LoadReport:
    with Deployment(workdir, url, lease_s=30.0, poll_s=0.05) as deployment:
        deployment.migrate()
        return run_load(deployment, config)


if __name__ == "__main__":
    sys.exit(main())
