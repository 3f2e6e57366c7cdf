"""Filter and batch benchmark: filtered search at N = 100k, and a batch of 100 queries.

Run ``.venv/bin/python -m bench.filters`` (``--help`` for options). On the synthetic clustered
vectors of :mod:`bench.query` (d' = 50, k = 10, stored-clip queries with exclude_self), with
synthetic metadata (formats, durations, fps, names, upload times):

1. **filtered search in process**: per-query time of :class:`service.core.index.ExactIndex`
   unfiltered, and with filters keeping about 1 % of the clips: a duration range, a label and
   a format together, a name substring. "cold" clears the index's cache of matching rows
   before every query (each query tests the metadata of all N clips), "warm" lets it work
   (a client paging or repeating a filter);
2. **batch in process**: 100 queries answered by 100 ``search`` calls, then by one
   ``search_many`` (matrix-matrix products), unfiltered and under the 1 % label + format filter;
3. **batch over HTTP**: the same 100 queries as 100 ``POST /v1/search`` requests, then as one
   ``POST /v1/search/batch``, through FastAPI's TestClient (in-process ASGI, the whole route:
   validation, the catalog-version check in SQLite, the search, the JSON answer).

BLAS runs on one thread (threadpoolctl) as in the API process. Each figure is the median over
``--rounds`` rounds. ``--write-docs`` replaces the "## Filters and batches" section of
docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np

from bench.query import DIM, REPO, K, report, synthetic_app, synthetic_vectors, write_docs

HEADING = "## Filters and batches"
_LABELS = ("class_07", "class_08", "class_09", "class_10")  # 4 of 40 classes, x 10 % c3d
BATCH = 100


def synthetic_metadata(n: int, seed: int = 0) -> dict[str, list]:
    """Per-clip formats, durations, fps, names and upload times, one list per field."""
    rng = np.random.default_rng(seed)
    t0 = datetime(2026, 1, 1, tzinfo=UTC)
    formats = np.array(["bvh", "amc", "c3d", "joints"])[rng.choice(4, n, p=[0.5, 0.3, 0.1, 0.1])]
    words = np.array(["walk", "run", "kick", "jump", "idle", "wave", "turn", "sit"])
    names = [
        f"{words[a]}_{words[b]}_{i}" for i, (a, b) in enumerate(rng.integers(0, len(words), (n, 2)))
    ]
    for i in rng.choice(n, n // 100, replace=False):  # 1 % hold a rare word
        names[i] = f"cartwheel_{i}"
    return {
        "formats": formats.tolist(),
        "duration_s": rng.uniform(0.0, 100.0, n).tolist(),
        "fps": rng.choice([30.0, 60.0, 120.0], n).tolist(),
        "names": names,
        "source_joints": rng.choice([22, 31], n).tolist(),
        "created_at": [t0 + timedelta(seconds=int(s)) for s in rng.integers(0, 10**7, n)],
    }


def _filters() -> dict[str, object]:
    from service.core.filters import ClipFilter

    return {
        "duration range (1 %)": ClipFilter(min_duration_s=10.0, max_duration_s=11.0),
        "label + format (1 %)": ClipFilter(labels=_LABELS, formats=("c3d",)),
        "name contains (1 %)": ClipFilter(name_contains="CARTWHEEL"),
    }


def _ms(samples_s: list[float]) -> dict[str, float]:
    ms = np.asarray(samples_s) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99))}


def _median(rounds: list[dict[str, float]]) -> dict[str, float]:
    return {key: float(statistics.median(r[key] for r in rounds)) for key in rounds[0]}


def build_index(n: int):
    """The index of n synthetic clips with metadata; returns (index, ids, vectors, meta)."""
    from service.core.filters import ClipMetadata
    from service.core.index import ExactIndex

    ids, vectors, labels = synthetic_vectors(n)
    meta = ClipMetadata.build(labels=labels, **synthetic_metadata(n))
    return ExactIndex().build(ids, vectors, labels, meta), ids, vectors, labels, meta


def bench_filtered(index, ids, vectors, n_queries: int) -> dict[str, dict[str, float]]:
    """Per-query p50/p99 unfiltered, and per filter cold and warm."""
    rng = np.random.default_rng(1)
    picks = rng.integers(0, len(ids), size=n_queries)
    out: dict[str, dict[str, float]] = {}

    def run(where, cold: bool) -> dict[str, float]:
        times = []
        for p in picks:
            if cold:
                index._mask_cache.clear()  # noqa: SLF001 - the cold case is the point
            t0 = time.perf_counter()
            index.search(vectors[p], K, exclude={ids[p]}, where=where)
            times.append(time.perf_counter() - t0)
        return _ms(times)

    for p in picks[:20]:
        index.search(vectors[p], K, exclude={ids[p]})
    out["unfiltered"] = run(None, cold=False)
    for name, where in _filters().items():
        kept = index.matching_rows(where).size / index.size
        out[f"{name}, cold"] = {**run(where, cold=True), "kept": kept}
        out[f"{name}, warm"] = {**run(where, cold=False), "kept": kept}
    return out


def bench_selection(index, vectors, n_queries: int) -> dict[str, float]:
    """Per-query time of finding the k-th smallest of N values: sampled bound against a full
    partition (what the index did before), on the same |x|^2 - 2 x.q vectors."""
    from service.core.index import _kth_smallest

    rng = np.random.default_rng(4)
    sampled, full = [], []
    norms = np.einsum("ij,ij->i", vectors, vectors)
    for p in rng.integers(0, vectors.shape[0], size=n_queries):
        d2 = norms - 2.0 * (vectors @ vectors[p])
        t0 = time.perf_counter()
        a = _kth_smallest(d2, K + 1)
        t1 = time.perf_counter()
        b = float(np.partition(d2, K)[K])
        t2 = time.perf_counter()
        if a != b:
            raise RuntimeError("the sampled k-th smallest differs from the partition's")
        sampled.append(t1 - t0)
        full.append(t2 - t1)
    return {
        "sampled_p50_ms": float(np.median(sampled) * 1e3),
        "partition_p50_ms": float(np.median(full) * 1e3),
    }


def bench_batch(index, ids, vectors) -> dict[str, dict[str, float]]:
    """Wall time of 100 queries one by one and as one search_many, with and without filter."""
    rng = np.random.default_rng(2)
    picks = rng.integers(0, len(ids), size=BATCH)
    excludes = [{ids[p]} for p in picks]
    out = {}
    for name, where in (
        ("unfiltered", None),
        ("label + format (1 %)", _filters()["label + format (1 %)"]),
    ):
        index.search(vectors[picks[0]], K, where=where)  # the filter's rows cached for both
        t0 = time.perf_counter()
        singles = [
            index.search(vectors[p], K, exclude=excludes[i], where=where)
            for i, p in enumerate(picks)
        ]
        single_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        many = index.search_many(vectors[picks], [K] * BATCH, where=where, excludes=excludes)
        batch_s = time.perf_counter() - t0
        for a, b in zip(singles, many, strict=True):  # the batch answers what the singles do
            if not (np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])):
                raise RuntimeError("search_many disagrees with search")
        out[name] = {"single_ms": single_s * 1e3, "batch_ms": batch_s * 1e3}
    return out


def bench_http(n: int, n_rounds: int) -> dict[str, dict[str, float]]:
    """100 POST /v1/search against one POST /v1/search/batch, through TestClient."""
    from fastapi.testclient import TestClient

    out: dict[str, list[dict[str, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        index, ids, _vectors, labels, meta = build_index(n)
        app = synthetic_app(Path(tmp), ids, labels, index, meta)
        rng = np.random.default_rng(3)
        picks = [ids[i] for i in rng.integers(0, n, size=BATCH)]
        with TestClient(app) as client:
            for name, flt in (
                ("unfiltered", None),
                ("label + format (1 %)", {"labels": list(_LABELS), "formats": ["c3d"]}),
            ):
                queries = [
                    {"clip_id": c, "k": K, **({"filter": flt} if flt else {})} for c in picks
                ]
                for q in queries[:10]:  # warm up
                    client.post("/v1/search", json=q)
                rounds = []
                for _ in range(n_rounds):
                    t0 = time.perf_counter()
                    singles = [client.post("/v1/search", json=q).json() for q in queries]
                    single_s = time.perf_counter() - t0
                    t0 = time.perf_counter()
                    r = client.post("/v1/search/batch", json={"queries": queries})
                    batch_s = time.perf_counter() - t0
                    if r.status_code != 200 or r.json()["answers"] != singles:
                        raise RuntimeError(f"batch answer differs: {r.text[:200]}")
                    rounds.append({"single_ms": single_s * 1e3, "batch_ms": batch_s * 1e3})
                out[name] = rounds
    return {name: _median(rounds) for name, rounds in out.items()}


def _section(result: dict, command: str) -> str:
    n = result["n"]
    lines = [
        HEADING,
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs shared with other jobs (load "
        f"average {result['load_average']:.1f} when the run ended), Python "
        f"{platform.python_version()}, numpy {np.__version__}, BLAS on one thread. N = {n:,} "
        f"synthetic clustered vectors (bench.query's), d' = {DIM}, k = {K}, stored-clip "
        "queries with exclude_self, synthetic metadata; medians over "
        f"{result['rounds']} rounds.",
        "",
        "Filtered search, per query (in process, `ExactIndex.search`). *Cold*: the index's "
        "cache of matching rows is cleared before each query, so every query tests all N "
        "clips' metadata; *warm*: the cache answers (the same filter again, the next page).",
        "",
        "| filter | kept | p50 (ms) | p99 (ms) |",
        "|---|---:|---:|---:|",
    ]
    for name, row in result["filtered"].items():
        kept = f"{row['kept'] * 100:.2f} %" if "kept" in row else "100 %"
        lines.append(f"| {name} | {kept} | {row['p50_ms']:.3f} | {row['p99_ms']:.3f} |")
    lines += [
        "",
        f"Batch of {BATCH} queries (k = {K}): {BATCH} single searches against one batch, wall "
        "time for all of them; the batch's answers were checked equal to the singles'.",
        "",
        "| where | filter | 100 singles (ms) | one batch (ms) | speed-up |",
        "|---|---|---:|---:|---:|",
    ]
    for where, rows in (("in process", result["batch"]), ("HTTP (TestClient)", result["http"])):
        for name, row in rows.items():
            lines.append(
                f"| {where} | {name} | {row['single_ms']:.1f} | {row['batch_ms']:.1f} | "
                f"{row['single_ms'] / row['batch_ms']:.2f}× |"
            )
    lines += [
        "",
        f"Selecting the k-th smallest of the N = {n:,} values of an unfiltered search, per "
        f"query: {result['selection']['sampled_p50_ms']:.3f} ms from a 1/16 sample's bound "
        f"(`_kth_smallest`) against {result['selection']['partition_p50_ms']:.3f} ms for a "
        "`numpy.partition` of all N (the index used `argpartition` of all N before issue 14, "
        "slower still), the same value checked for each query.",
        "",
        "Target: at N = 100k, a filter keeping 1 % of the clips no slower (p50) than an "
        "unfiltered search. The index tests the filter on metadata arrays held with it (label "
        "and format codes by a lookup table, ranges by comparisons: well under 1 ms at 100k), "
        "then computes distances over the matching columns only. `name_contains` is the "
        "costly test when cold: one regular-expression scan of all N folded names joined in "
        "one string, plus a Python step per matching name, so it costs more than an "
        "unfiltered search the first time and the cached rows afterwards (the next page, the "
        "same filter again; the last 64 distinct filters per index are kept).",
        "",
        "The batch ranks each group of queries sharing a filter with matrix-matrix products "
        "(blocks of 32 queries), so the index matrix is read once per block instead of once "
        "per query; each query still adds the norms, selects its own k best among the N "
        "values and recomputes its candidates' exact distances, which bounds the in-process "
        "gain. Over HTTP most of the time of 100 single requests is "
        "per request (validation, the catalog-version check in SQLite, JSON encoding), which "
        "the batch pays once. Absolute figures on this shared machine move with its load "
        "(compare the unfiltered p50 with the Query section's); each round runs every case, "
        "so ratios within one run are the meaningful figures.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark."""
    from threadpoolctl import threadpool_limits

    parser = argparse.ArgumentParser(prog="python -m bench.filters", description=__doc__)
    parser.add_argument("--n", type=int, default=100_000, help="clips in the index")
    parser.add_argument("--queries", type=int, default=300, help="in-process queries per case")
    parser.add_argument("--rounds", type=int, default=3, help="rounds per measurement (median)")
    parser.add_argument("--no-http", action="store_true", help="skip the HTTP part")
    parser.add_argument("--write-docs", action="store_true", help="update docs/BENCHMARKS.md")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "filters.json")
    parser.add_argument(
        "--report",
        metavar="COMMAND",
        help="only rewrite the docs section from --out, saying it was measured by COMMAND",
    )
    args = parser.parse_args(argv)
    if args.report:
        write_docs(_section(json.loads(args.out.read_text()), args.report), heading=HEADING)
        return 0
    with threadpool_limits(1):
        index, ids, vectors, _labels, _meta = build_index(args.n)
        filtered = [bench_filtered(index, ids, vectors, args.queries) for _ in range(args.rounds)]
        batch = [bench_batch(index, ids, vectors) for _ in range(args.rounds)]
        selection = [bench_selection(index, vectors, args.queries) for _ in range(args.rounds)]
        del index
        http = {} if args.no_http else bench_http(args.n, args.rounds)
    result = {
        "n": args.n,
        "rounds": args.rounds,
        "filtered": {key: _median([r[key] for r in filtered]) for key in filtered[0]},
        "batch": {key: _median([r[key] for r in batch]) for key in batch[0]},
        "selection": _median(selection),
        "http": http,
        "load_average": os.getloadavg()[0],
    }
    print(json.dumps(result, indent=2))
    report(
        result, args.out, "bench.filters", argv, _section, write=args.write_docs, heading=HEADING
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
