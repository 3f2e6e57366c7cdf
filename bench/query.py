"""Search benchmark: per-query time in process, beside faiss, and latency/throughput over HTTP.

Run ``.venv/bin/python -m bench.query`` (``--help`` for options). For each N (default 10k and
100k synthetic clips, d' = 50):

1. **in process**: :class:`service.core.index.ExactIndex` answers queries (stored clips, k = 10,
   exclude self) one at a time; per-query wall time p50 / p99 / mean;
2. **faiss** ``IndexFlatL2`` on the same float32 vectors, one query per call (k + 1, self
   dropped), when ``faiss`` imports (install it apart, never as a project dependency:
   ``pip install --target /tmp/faiss_pkgs faiss-cpu`` and pass ``--faiss-path /tmp/faiss_pkgs``);
3. **HTTP**: a uvicorn process on 127.0.0.1 serves ``POST /v1/search`` from a fresh SQLite
   database; the client sends a bounded number of requests sequentially over one keep-alive
   connection (latency p50 / p99), then from several threads (throughput).

The server's index snapshot is installed directly from the synthetic vectors (``--serve`` mode
below) rather than ingested, which would need N real clips; every request still runs the whole
route: validation, the catalog-version check against the database, the search and the JSON
answer. ``--write-docs`` replaces the "## Query" section of docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tests.harness import free_port

REPO = Path(__file__).resolve().parents[1]
DIM = 50
K = 10
N_CLASSES = 40


def synthetic_vectors(n: int, seed: int = 0) -> tuple[list[str], np.ndarray, list[str]]:
    """Clustered float32 vectors like embedded clips: ids, (n, DIM) vectors, labels."""
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((N_CLASSES, DIM)) * 3.0
    classes = rng.integers(0, N_CLASSES, size=n)
    vectors = (centres[classes] + rng.standard_normal((n, DIM))).astype(np.float32)
    ids = [f"c_{i:016d}" for i in range(n)]
    labels = [f"class_{c:02d}" for c in classes]
    return ids, vectors, labels


def _percentiles(samples_s: list[float]) -> dict[str, float]:
    ms = np.asarray(samples_s) * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
    }


def _median_round(rounds: list[dict[str, float]]) -> dict[str, float]:
    """Per statistic, the median over rounds (the machine's load varies between rounds)."""
    return {key: float(statistics.median(r[key] for r in rounds)) for key in rounds[0]}


def bench_in_process(ids, vectors, labels, n_queries: int) -> dict[str, float]:
    """Per-query time of ExactIndex (k=10, exclude self), BLAS limited to one thread."""
    from threadpoolctl import threadpool_limits

    from service.core.index import ExactIndex

    with threadpool_limits(1):
        return _bench_in_process(ExactIndex, ids, vectors, labels, n_queries)


def _bench_in_process(cls, ids, vectors, labels, n_queries: int) -> dict[str, float]:
    ExactIndex = cls  # noqa: N806

    start = time.perf_counter()
    index = ExactIndex().build(ids, vectors, labels)
    build_s = time.perf_counter() - start
    rng = np.random.default_rng(1)
    picks = rng.integers(0, len(ids), size=n_queries)
    for p in picks[:20]:  # warm up
        index.search(vectors[p], K, exclude={ids[p]})
    times = []
    for p in picks:
        t0 = time.perf_counter()
        index.search(vectors[p], K, exclude={ids[p]})
        times.append(time.perf_counter() - t0)
    return {"build_s": build_s, **_percentiles(times)}


def bench_faiss(vectors, n_queries: int) -> dict[str, float] | str:
    """Per-query time of faiss IndexFlatL2 on the same vectors, or why it could not run."""
    try:
        import faiss
    except ImportError as exc:
        return f"faiss not importable ({exc})"
    faiss.omp_set_num_threads(1)  # one thread, like the in-process search
    index = faiss.IndexFlatL2(vectors.shape[1])
    index.add(vectors)
    rng = np.random.default_rng(1)
    picks = rng.integers(0, vectors.shape[0], size=n_queries)
    for p in picks[:20]:
        index.search(vectors[p : p + 1], K + 1)
    times = []
    for p in picks:
        t0 = time.perf_counter()
        index.search(vectors[p : p + 1], K + 1)
        times.append(time.perf_counter() - t0)
    return {"threads": faiss.omp_get_max_threads(), **_percentiles(times)}


# --------------------------------------------------------------------------------- HTTP server
def synthetic_app(workdir: Path, ids, labels, learned, meta=None):
    """An API app on a fresh SQLite database whose snapshot serves ``learned`` (an ExactIndex).

    The snapshot names model 1 (random W, unit scale) and holds ``ids`` with their ``labels``
    (and the clips' ``meta``, a ClipMetadata, for filters); every request still checks the
    catalog version against the database.
    """
    from service.api.app import create_app
    from service.core.db.migrate import upgrade
    from service.core.db.repositories import CatalogRepository
    from service.core.index import IndexSnapshot, LoadedModel
    from service.core.settings import Settings

    url = f"sqlite:///{workdir / 'bench.db'}"
    upgrade(url)
    settings = Settings(
        database_url=url,
        data_dir=workdir / "data",
        admin_token="bench-admin-token-0123456789",
        embedded_worker=False,
    )
    app = create_app(settings)
    with app.state.session_factory() as session:
        version = CatalogRepository(session).version()
    rng = np.random.default_rng(2)
    model = LoadedModel(
        version=1,
        descriptor="vgpd@1",
        components=rng.standard_normal((DIM, 1683)),
        feature_scale=np.ones(1683),
    )
    app.state.index.install(
        IndexSnapshot(
            catalog_version=version,
            descriptor=model.descriptor,
            model=model,
            feature_scale=model.feature_scale,
            learned=learned,
            euclidean=None,
            names={i: i for i in ids},
            labels=dict(zip(ids, labels, strict=True)),
            meta=meta,
        )
    )
    return app


def serve(n: int, port: int, workdir: Path) -> None:
    """Run the API on 127.0.0.1:port with a synthetic index of n clips (``--serve`` mode)."""
    import uvicorn

    from service.core.index import ExactIndex

    ids, vectors, labels = synthetic_vectors(n)
    app = synthetic_app(workdir, ids, labels, ExactIndex().build(ids, vectors, labels))
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", access_log=False)


def bench_http(n: int, n_requests: int, n_threads: int, n_rounds: int = 3) -> dict[str, float]:
    """Latency (sequential) and throughput (threads) of POST /v1/search over HTTP."""
    from kinemetric.client import Client, ClientError

    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "bench.query", "--serve", str(n), "--port", str(port)]
        cmd += ["--workdir", tmp]
        proc = subprocess.Popen(cmd, cwd=REPO)
        base = f"http://127.0.0.1:{port}"
        try:
            with Client(base, retries=0, timeout_s=30) as client:
                client.wait_until_up(timeout_s=300, poll_s=0.2, alive=lambda: proc.poll() is None)
                ids, _, _ = synthetic_vectors(n)
                rng = np.random.default_rng(3)
                picks = [ids[i] for i in rng.integers(0, n, size=n_requests)]
                for cid in picks[:50]:  # warm up
                    client.search(cid, k=K)
                rounds = []
                for _ in range(n_rounds):
                    times = []
                    for cid in picks:
                        t0 = time.perf_counter()
                        answer = client.search(cid, k=K)
                        times.append(time.perf_counter() - t0)
                        if len(answer["results"]) != K:
                            raise RuntimeError(f"bad answer: {str(answer)[:200]}")
                    rounds.append(_percentiles(times))
            per_thread = n_requests // n_threads
            errors: list[str] = []

            def run(chunk: list[str]) -> None:
                with Client(base, retries=0, timeout_s=30) as c:
                    for cid in chunk:
                        try:
                            c.search(cid, k=K)
                        except ClientError:
                            errors.append(cid)

            threads = [
                threading.Thread(target=run, args=(picks[i * per_thread : (i + 1) * per_thread],))
                for i in range(n_threads)
            ]
            t0 = time.perf_counter()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            wall = time.perf_counter() - t0
            if errors:
                raise RuntimeError(f"{len(errors)} failed requests in the throughput run")
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    return {
        **_median_round(rounds),
        "rounds": n_rounds,
        "requests": n_requests,
        "throughput_rps": per_thread * n_threads / wall,
        "threads": n_threads,
    }


# ------------------------------------------------------------------------------------- report
def _section(results: list[dict], command: str) -> str:
    lines = [
        "## Query",
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs shared with other jobs (load "
        f"average {os.getloadavg()[0]:.1f} when the run ended), Python "
        f"{platform.python_version()}, numpy {np.__version__}. Synthetic "
        f"clustered vectors, d' = {DIM}, k = {K}, queries are stored clips with exclude_self; "
        "in-process and faiss timings use one thread each (threadpoolctl, omp_set_num_threads). "
        "Each figure is the median over the rounds of the command. "
        "The HTTP server is uvicorn (one process) on 127.0.0.1 with its index snapshot installed "
        "from the vectors; every request runs validation, the catalog-version check in SQLite, "
        "the search and the JSON answer. faiss-cpu was installed apart from the project "
        "(`pip install --target`), never as a dependency.",
        "",
        "| N | in-process p50 / p99 (ms) | faiss IndexFlatL2 p50 / p99 (ms) | ratio p50 / mean "
        "| HTTP p50 / p99 (ms) | HTTP throughput (req/s) |",
        "|---:|---|---|---:|---|---:|",
    ]
    for r in results:
        own = r["in_process"]
        fa = r["faiss"]
        if isinstance(fa, dict):
            n_threads = int(fa["threads"])
            threads = f"{n_threads} thread" + ("s" if n_threads != 1 else "")
            fa_text = f"{fa['p50_ms']:.3f} / {fa['p99_ms']:.3f} ({threads})"
            ratio = f"{own['p50_ms'] / fa['p50_ms']:.2f}× / {own['mean_ms'] / fa['mean_ms']:.2f}×"
        else:
            fa_text, ratio = f"skipped: {fa}", "n/a"
        http = r.get("http")
        if http:
            http_text = f"{http['p50_ms']:.2f} / {http['p99_ms']:.2f}"
            rps = f"{http['throughput_rps']:.0f} ({http['threads']} client threads)"
        else:
            http_text, rps = "not run", "not run"
        lines.append(
            f"| {r['n']:,} | {own['p50_ms']:.3f} / {own['p99_ms']:.3f} | {fa_text} | {ratio} "
            f"| {http_text} | {rps} |"
        )
    lines += [
        "",
        "Targets: in-process search at N = 100k within 1.5× of faiss's per-query time; HTTP "
        "p50 ≤ 10 ms at N = 100k.",
        "",
        "Notes. The index keeps its matrix column-major, `(d', N)`: the product then streams "
        "each coordinate over contiguous memory, about 1.5× faster than row-major at N = 100k. "
        "The API process runs BLAS single-threaded (`service.api.app`): with OpenBLAS's default "
        "two threads on this busy machine one 100k search took about 15 ms instead of 1.7 ms, "
        "and HTTP p50 was 20 ms; requests get their parallelism from the server's thread "
        "pool instead. Latency percentiles on a shared machine carry its noise: the p99 column "
        "mostly measures other jobs. The HTTP requests go through `kinemetric.client.Client` "
        "(no retries), whose own cost is within the noise (`python -m bench.client_overhead`: "
        "client / raw-httpx p50 ratios 1.009, 1.052 and 0.984 in three runs).",
        "",
    ]
    return "\n".join(lines)


def write_docs(section: str, heading: str = "## Query") -> None:
    """Replace (or append) ``heading``'s section of docs/BENCHMARKS.md, keeping the others."""
    path = REPO / "docs" / "BENCHMARKS.md"
    text = path.read_text(encoding="utf-8") if path.exists() else "# Benchmarks\n"
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.strip() == heading), None)
    if start is None:
        new = text.rstrip("\n") + "\n\n" + section.rstrip("\n") + "\n"
    else:
        end = next(
            (i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines)
        )
        new = "\n".join(lines[:start] + section.rstrip("\n").splitlines() + [""] + lines[end:])
        new = new.rstrip("\n") + "\n"
    path.write_text(new, encoding="utf-8")


def report(
    results: Any,
    out: Path,
    module: str,
    argv: list[str] | None,
    section: Callable[[Any, str], str],
    *,
    write: bool,
    heading: str = "## Query",
) -> None:
    """Save ``results`` as JSON in ``out``, print their docs section, and write it if asked.

    The section is ``section(results, command)``, ``command`` being ``python -m <module>``
    with the arguments of the run (without ``--write-docs``).
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    command = f"python -m {module} " + " ".join(
        a for a in (argv if argv is not None else sys.argv[1:]) if a != "--write-docs"
    )
    text = section(results, command.strip())
    print(text)
    if write:
        write_docs(text, heading)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark (or, with ``--serve``, the benchmark server)."""
    parser = argparse.ArgumentParser(prog="python -m bench.query", description=__doc__)
    parser.add_argument("--sizes", default="10000,100000", help="comma-separated N")
    parser.add_argument("--queries", type=int, default=500, help="in-process queries per N")
    parser.add_argument("--requests", type=int, default=1000, help="HTTP requests per N")
    parser.add_argument("--threads", type=int, default=4, help="client threads for throughput")
    parser.add_argument("--rounds", type=int, default=3, help="rounds per measurement (median)")
    parser.add_argument("--no-http", action="store_true", help="skip the HTTP part")
    parser.add_argument("--faiss-path", help="folder holding faiss (pip install --target)")
    parser.add_argument("--write-docs", action="store_true", help="update docs/BENCHMARKS.md")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "query.json")
    parser.add_argument("--serve", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--workdir", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve:
        serve(args.serve, args.port, args.workdir)
        return 0
    if args.faiss_path:
        sys.path.append(args.faiss_path)  # after the venv, so its numpy is not shadowed
    results = []
    for n in (int(s) for s in args.sizes.split(",")):
        ids, vectors, labels = synthetic_vectors(n)
        own_rounds, faiss_rounds = [], []
        for _ in range(args.rounds):  # interleaved, so both see the same load
            own_rounds.append(bench_in_process(ids, vectors, labels, args.queries))
            faiss_rounds.append(bench_faiss(vectors, args.queries))
        row = {"n": n, "in_process": _median_round(own_rounds), "rounds": args.rounds}
        ok = [f for f in faiss_rounds if isinstance(f, dict)]
        row["faiss"] = _median_round(ok) if ok else faiss_rounds[0]
        del ids, vectors, labels
        if not args.no_http:
            row["http"] = bench_http(n, args.requests, args.threads, args.rounds)
        results.append(row)
        print(json.dumps(row))
    report(results, args.out, "bench.query", argv, _section, write=args.write_docs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
