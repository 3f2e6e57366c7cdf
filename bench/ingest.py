"""Ingest benchmark: clips per second through the HTTP API and the job worker.

Run ``.venv/bin/python -m bench.ingest`` (``--help`` for options). It starts ``kinemetric serve``
on 127.0.0.1 with a fresh SQLite database, either with its embedded worker or with
``--workers N`` separate ``kinemetric worker`` processes, uploads the clips of a manifest
(default: the real dev clips, ``$KINEMETRIC_SHARED/data/mocap-dev/manifest.csv``;
``--synthetic M`` for procedural BVH clips instead) from ``--jobs`` client threads, and measures

- **upload rate**: clips accepted (202) per second of upload wall time;
- **end to end**: clips per second from the first upload until every clip is ``ready``
  (parse, canonical skeleton, GPD, VGPD, sketch, database write);
- the rate of the worker alone: clips per second from the end of the uploads until the last one
  is ready, when ingestion lags behind the uploads.

``--write-docs`` replaces the "## Ingest" section of docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from bench.features.common import MOCAP_DEV
from tests.harness import free_port, stop_process

REPO = Path(__file__).resolve().parents[1]
DEV_MANIFEST = MOCAP_DEV / "manifest.csv"
ADMIN = "bench-ingest-admin-token-0123456789"


def _items(manifest: Path | None, synthetic: int, workdir: Path):
    from service.api.cli import collect_items

    if synthetic:
        from kinemetric.synth import MOTION_KINDS, generate

        folder = workdir / "synthetic"
        folder.mkdir()
        for i in range(synthetic):
            kind = MOTION_KINDS[i % len(MOTION_KINDS)]
            (folder / f"{kind}_{i:04d}.bvh").write_text(generate(kind, seed=i).to_bvh())
        return collect_items(folder)
    assert manifest is not None  # the caller passes one of manifest and synthetic
    return collect_items(manifest)


def run(manifest: Path | None, synthetic: int, workers: int, jobs: int) -> dict[str, float]:
    """Upload every clip, wait until all are ready, and return the rates."""
    from kinemetric.client import Client

    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        items = _items(manifest, synthetic, workdir)
        size = sum(
            i.path.stat().st_size + (i.skeleton.stat().st_size if i.skeleton else 0) for i in items
        )
        port = free_port()
        env = os.environ | {
            "DATABASE_URL": f"sqlite:///{workdir / 'k.db'}",
            "KINEMETRIC_DATA_DIR": str(workdir / "data"),
            "KINEMETRIC_ADMIN_TOKEN": ADMIN,
            "KINEMETRIC_WORKER_POLL_S": "0.05",
            "KINEMETRIC_EMBEDDED_WORKER": "0" if workers else "1",
        }
        kinemetric = [sys.executable, "-m", "kinemetric.cli"]
        server = subprocess.Popen(
            [*kinemetric, "serve", "--port", str(port), "--log-level", "warning"],
            env=env,
            cwd=REPO,
            stdout=subprocess.DEVNULL,
        )
        procs = [server]
        base = f"http://127.0.0.1:{port}"
        try:
            with Client(base) as probe:
                probe.wait_until_up(timeout_s=120, poll_s=0.2, alive=lambda: server.poll() is None)
            for w in range(workers):
                procs.append(
                    subprocess.Popen(
                        [*kinemetric, "worker", "--worker-id", f"bench{w}"],
                        env=env,
                        cwd=REPO,
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL,
                    )
                )

            def upload(item) -> str:
                with Client(base, retries=0) as c:  # one connection per upload, as a browser
                    return c.upload(item.path, label=item.label, skeleton=item.skeleton)["id"]

            t0 = time.perf_counter()
            with ThreadPoolExecutor(max_workers=jobs) as pool:
                ids = list(pool.map(upload, items))
            t_uploaded = time.perf_counter()
            with Client(base) as c:
                while True:
                    statuses = {clip["id"]: clip["status"] for clip in c.clips(page_size=1000)}
                    pending = [i for i in ids if statuses.get(i) in ("queued", "processing")]
                    if not pending:
                        break
                    if time.perf_counter() - t0 > 1800:
                        raise RuntimeError(f"{len(pending)} clips still pending after 30 min")
                    time.sleep(0.05)
            t_ready = time.perf_counter()
            failed = sum(1 for i in ids if statuses.get(i) == "failed")
        finally:
            for proc in reversed(procs):
                stop_process(proc, timeout_s=60, sig=signal.SIGINT)
    n = len(ids)
    return {
        "clips": n,
        "megabytes": size / 1e6,
        "failed": failed,
        "workers": workers or "embedded",
        "upload_jobs": jobs,
        "upload_s": t_uploaded - t0,
        "upload_clips_per_s": n / (t_uploaded - t0),
        "end_to_end_s": t_ready - t0,
        "end_to_end_clips_per_s": n / (t_ready - t0),
        "worker_tail_s": t_ready - t_uploaded,
    }


def _section(results: list[dict], command: str, source: str) -> str:
    lines = [
        "## Ingest",
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs shared with other jobs (load "
        f"average {os.getloadavg()[0]:.1f} when the run ended), Python "
        f"{platform.python_version()}. Clips: {source}. `kinemetric serve` "
        "(uvicorn, SQLite in WAL mode) on 127.0.0.1; uploads from client threads; a clip counts "
        "when `GET /v1/clips` shows it `ready` (parsed, mapped to the 15 joints, GPD, VGPD and "
        "sketch computed and stored).",
        "",
        "| worker(s) | clips (MB) | failed | upload (clips/s) | end to end (s) "
        "| end to end (clips/s) | worker tail after the last upload (s) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        who = "embedded thread" if r["workers"] == "embedded" else f"{r['workers']} processes"
        lines.append(
            f"| {who} | {r['clips']} ({r['megabytes']:.1f}) | {r['failed']} "
            f"| {r['upload_clips_per_s']:.1f} | {r['end_to_end_s']:.1f} "
            f"| {r['end_to_end_clips_per_s']:.1f} | {r['worker_tail_s']:.1f} |"
        )
    lines += [
        "",
        "The embedded worker shares the API process (and its GIL) with the uploads; worker "
        "processes do not, and scale out (`docker-compose up --scale worker=N`, each claiming "
        "jobs with `FOR UPDATE SKIP LOCKED` on Postgres). On this 2-CPU machine shared with "
        "other jobs the rates vary by up to 2× between runs of the same command.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark."""
    from bench.query import write_docs

    parser = argparse.ArgumentParser(prog="python -m bench.ingest", description=__doc__)
    parser.add_argument("--manifest", type=Path, default=DEV_MANIFEST)
    parser.add_argument("--synthetic", type=int, default=0, help="M procedural BVH clips instead")
    parser.add_argument(
        "--workers", default="0,2", help="comma-separated worker process counts (0 = embedded)"
    )
    parser.add_argument("--jobs", type=int, default=4, help="client upload threads")
    parser.add_argument("--write-docs", action="store_true", help="update docs/BENCHMARKS.md")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "ingest.json")
    args = parser.parse_args(argv)
    if not args.synthetic and not args.manifest.is_file():
        print(f"no manifest at {args.manifest}; use --synthetic M", file=sys.stderr)
        return 2
    results = []
    for workers in (int(w) for w in args.workers.split(",")):
        row = run(None if args.synthetic else args.manifest, args.synthetic, workers, args.jobs)
        print(json.dumps(row))
        results.append(row)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    source = (
        f"{args.synthetic} synthetic BVH clips (kinemetric.synth, 30 fps)"
        if args.synthetic
        else "the real dev set (HDM05 ASF/AMC at 120 fps and Bandai-Namco BVH at 30 fps)"
    )
    command = "python -m bench.ingest " + " ".join(
        a for a in (argv if argv is not None else sys.argv[1:]) if a != "--write-docs"
    )
    section = _section(results, command.strip(), source)
    print(section)
    if args.write_docs:
        write_docs(section, heading="## Ingest")
    return 0


if __name__ == "__main__":
    sys.exit(main())
