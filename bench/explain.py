"""What ``explain`` adds to a search: latency at k = 10 and k = 100, and where it goes.

Run ``.venv/bin/python -m bench.explain`` (``--help`` for options). A fresh database (SQLite in a
temporary folder, or a fresh Postgres database with ``--postgres``) gets N ready clips with
random ``motion@1`` vectors (3655 features; a two-level sketch, since a model is active and no
scale is fitted) and an active model of ``--components`` rows, as a real training of the dev set
gives (``n_components`` of the order of a hundred). Then, one BLAS thread (as the API runs):

1. the search use case (:func:`service.api.services.search.search_by_clip`, the whole answer
   without HTTP), interleaved ``explain`` off and on, per query p50 and mean, for k = 10 and 100,
   under both metrics;
2. the explanation's parts: reading the k + 1 raw vectors from the database
   (:meth:`IndexSnapshot.raw_vectors`) and the contributions themselves
   (:meth:`DescriptorGroups.contributions` and the ranking);
3. the alternative of keeping every raw vector in memory: the gather of k rows from an
   (N, 3655) float64 array, and what that array costs per clip.

``--write-docs`` replaces the "## Explain" section of docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from tests.harness import PG_ADMIN_URL, PostgresDatabase

REPO = Path(__file__).resolve().parents[1]
DESCRIPTOR = "motion@1"


def _populate(app, n: int, n_components: int, seed: int) -> list[str]:
    """N ready clips with random motion@1 vectors and an active model; returns their ids."""
    from kinemetric.features.descriptor import get_descriptor
    from service.core.db.base import utcnow
    from service.core.db.repositories import CatalogRepository, ClipRepository, ModelRepository

    rng = np.random.default_rng(seed)
    n_features = get_descriptor(DESCRIPTOR).n_features
    sketch = np.stack([np.zeros(1683), np.ones(1683)])  # (2, 1683): unused with a model
    ids = []
    with app.state.session_factory() as session, session.begin():
        repo = ClipRepository(session)
        now = utcnow()
        for i in range(n):
            clip = repo.add(
                name=f"clip{i}", format="bvh", sha256=f"{i:064x}", size_bytes=1, now=now
            )
            repo.upsert_features(
                clip.id,
                vgpd=rng.random(1683),
                sketch=sketch,
                n_frames_used=60,
                body_size_m=1.7,
                config_version="bench",
                now=now,
                vectors={DESCRIPTOR: rng.random(n_features)},
            )
            repo.mark_ready(clip, frames=60, fps=30.0, duration_s=2.0, skeleton={}, now=now)
            ids.append(clip.public_id)
        models = ModelRepository(session)
        model = models.create(now=now, descriptor=DESCRIPTOR, params={})
        path = app.state.models.save(
            model.version,
            components=rng.standard_normal((n_components, n_features)) / np.sqrt(n_features),
            feature_scale=rng.random(n_features),
            descriptor=DESCRIPTOR,
        )
        models.mark_ready(
            model,
            params={},
            metrics={},
            n_labeled=0,
            n_unlabeled=n,
            n_classes=0,
            file_path=str(path),
            now=now,
        )
        models.activate(model, now=now)
        CatalogRepository(session).bump(now=now)
    return ids


def _time(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _ms(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e3
    return {"p50": float(np.median(a)), "mean": float(a.mean())}


def bench(database_url: str, data_dir: Path, n: int, n_components: int, n_queries: int) -> dict:
    """Run the measurements on one database; returns the figures."""
    from threadpoolctl import threadpool_limits

    from kinemetric.features.groups import descriptor_groups, distance_shares
    from service.api.app import create_app
    from service.api.schemas import SearchIn
    from service.api.services.search import search_by_clip
    from service.core.db.migrate import upgrade
    from service.core.settings import Settings

    upgrade(database_url)
    settings = Settings(
        database_url=database_url,
        data_dir=data_dir,
        admin_token="bench-admin-token-0123456789abcdef",
        embedded_worker=False,
        env="test",
        descriptor=DESCRIPTOR,
    )
    app = create_app(settings)
    ids = _populate(app, n, n_components, seed=0)
    index, factory = app.state.index, app.state.session_factory
    snapshot = index.current()  # built once, outside the timings
    snapshot.euclidean()
    rng = np.random.default_rng(1)
    queries = [ids[i] for i in rng.integers(0, n, size=n_queries)]
    out: dict = {"n": n, "n_components": n_components, "search": {}, "parts": {}}
    with threadpool_limits(1):
        for metric in ("learned", "euclidean"):
            for k in (10, 100):
                off: list[float] = []
                on: list[float] = []
                for q in queries:  # interleaved: the machine's load hits both alike
                    for explain, sink in ((False, off), (True, on)):
                        body = SearchIn(clip_id=q, k=k, metric=metric, explain=explain)
                        t0 = time.perf_counter()
                        answer = search_by_clip(index, factory, body)
                        sink.append(time.perf_counter() - t0)
                    assert all(h.explain for h in answer.results)
                a, b = _ms(off), _ms(on)
                out["search"][(metric, k)] = {
                    "off": a,
                    "on": b,
                    "added_p50": b["p50"] - a["p50"],
                    "added_mean": b["mean"] - a["mean"],
                }
        groups = descriptor_groups(DESCRIPTOR)
        model = snapshot.model
        for k in (10, 100):
            hits = [list(rng.choice(ids, size=k, replace=False)) for _ in range(n_queries)]
            read = []
            for h, q in zip(hits, queries, strict=True):
                t0 = time.perf_counter()
                raw = snapshot.raw_vectors([*h, q])
                read.append(time.perf_counter() - t0)
            x = np.stack([raw[i] for i in hits[-1]])
            delta = (raw[queries[-1]] - x) * snapshot.feature_scale

            def compute(delta=delta) -> None:
                s = distance_shares(groups.contributions(delta, model.components))
                np.argsort(-s, axis=1, kind="stable")[:, :3]

            memory = rng.random((n, groups.n_features))
            rows = rng.integers(0, n, size=k + 1)
            out["parts"][k] = {
                "read": _ms(read),
                "compute": _ms(_time(compute, n_queries)),
                "gather_in_memory": _ms(_time(lambda m=memory, r=rows: m[r], n_queries)),
            }
    out["bytes_per_clip_in_memory"] = groups.n_features * 8
    out["bytes_per_clip_index"] = n_components * 4
    app.state.engine.dispose()
    return out


def render(results: dict[str, dict], command: str) -> str:
    """The "## Explain" section of docs/BENCHMARKS.md."""
    load = os.getloadavg()[0]
    any_result = next(iter(results.values()))
    lines = [
        "## Explain",
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs shared with other jobs (load "
        f"average {load:.1f} when the run ended), Python {platform.python_version()}, numpy "
        f"{np.__version__}. N = {any_result['n']:,} ready clips of `motion@1` (3655 features), "
        f"an active model of d' = {any_result['n_components']} components; the search use case "
        "`search_by_clip` in process (no HTTP), one BLAS thread, `explain` off and on "
        "interleaved over the same queries (stored clips, exclude_self); medians (p50) and "
        "means per query in ms.",
        "",
        "| database | metric | k | explain off p50 / mean | explain on p50 / mean "
        "| added p50 / mean |",
        "|---|---|---:|---|---|---|",
    ]
    for db, res in results.items():
        for (metric, k), row in res["search"].items():
            lines.append(
                f"| {db} | {metric} | {k} | {row['off']['p50']:.2f} / {row['off']['mean']:.2f} "
                f"| {row['on']['p50']:.2f} / {row['on']['mean']:.2f} "
                f"| **{row['added_p50']:.2f}** / {row['added_mean']:.2f} |"
            )
    lines += [
        "",
        "Where the added time goes (p50 ms): reading the k + 1 raw vectors from the database in "
        "one query, the contributions of all k hits (two products with the model's components, "
        "the per-group sums, the ranking), and beside them the alternative of keeping every raw "
        "vector in memory (a gather of k + 1 rows of an (N, 3655) float64 array).",
        "",
        "| database | k | read raw vectors | contributions | in-memory gather instead |",
        "|---|---:|---:|---:|---:|",
    ]
    for db, res in results.items():
        for k, part in res["parts"].items():
            lines.append(
                f"| {db} | {k} | {part['read']['p50']:.2f} | {part['compute']['p50']:.2f} "
                f"| {part['gather_in_memory']['p50']:.3f} |"
            )
    per_clip = any_result["bytes_per_clip_in_memory"]
    index_bytes = any_result["bytes_per_clip_index"]
    reads = ", ".join(
        f"{db} {res['parts'][10]['read']['p50']:.1f} / {res['parts'][100]['read']['p50']:.1f} ms"
        for db, res in results.items()
    )
    lines += [
        "",
        "Choice: the raw vectors are read from the database, for the k hits (and a stored query) "
        "of the answer only. Keeping them in memory would save that read (k = 10 / 100: "
        f"{reads}) but cost {per_clip / 1024:.1f} KiB per clip in every replica "
        f"({per_clip * 100_000 / 2**30:.1f} GiB at N = 100k), {per_clip // index_bytes}x the "
        f"embedded vector the index holds ({index_bytes} bytes at d' = "
        f"{any_result['n_components']}), for every search, explained or not.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Command line: run, print the section, optionally write it into docs/BENCHMARKS.md."""
    from bench.query import write_docs

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--clips", type=int, default=2000, help="N ready clips (default 2000)")
    parser.add_argument("--components", type=int, default=130, help="model rows d' (130)")
    parser.add_argument("--queries", type=int, default=100, help="queries per setting (100)")
    parser.add_argument(
        "--postgres", action="store_true", help=f"also on Postgres ({PG_ADMIN_URL})"
    )
    parser.add_argument("--write-docs", action="store_true", help="update docs/BENCHMARKS.md")
    args = parser.parse_args(argv)
    results: dict[str, dict] = {}
    with ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-explain-")))
        urls = {"SQLite": f"sqlite:///{tmp / 'kinemetric.db'}"}
        if args.postgres:
            urls["Postgres"] = stack.enter_context(PostgresDatabase(PG_ADMIN_URL))
        for name, url in urls.items():
            results[name] = bench(url, tmp / f"data-{name}", args.clips, args.components,
                                  args.queries)  # fmt: skip
    command = "python -m bench.explain" + (" --postgres" if args.postgres else "")
    if args.clips != 2000:
        command += f" --clips {args.clips}"
    section = render(results, command)
    print(section)
    if args.write_docs:
        write_docs(section, heading="## Explain")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
