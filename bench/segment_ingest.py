"""Segment search end to end: the ingest job of a long take, its stored windows, the window index.

Run ``.venv/bin/python -m bench.segment_ingest`` (``--help`` for options). It chains synthetic
motions (one skeleton) into a take of ``--minutes`` minutes at 30 fps, written as one BVH, stores
it as an upload in a fresh SQLite database, and runs the ingest job through the worker
(:class:`worker.loop.Worker`, the service's handler: parse once, features and windows, blobs,
rows), ``--rounds`` times on fresh databases. It measures, each round:

- **job**: the worker's time for the whole ingest job (claim to completion);
- **features only**: :func:`kinemetric.pipeline.extract_features` of the same bytes (what the job
  computed before segment search: parse, features, sketch);
- **windows**: job minus features only, the worker time segment search adds (the windows'
  computation, their encoding, the blob and the ``clip_window`` rows);

and once: the number of windows, the blob's size (disk per hour of takes), and the memory of the
window index of the take under the Euclidean metric (raw scaled vectors, ``n_features`` wide) and
under a model of ``--components`` components, per indexed hour, with the time to build them and
the latency of a segment search (median of 20 queries).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from service.core.window_index import WindowIndex

KINDS = ("walk", "squat", "wave", "jump", "kick", "run", "punch", "bow")
PIECE_FRAMES = 300  # 10 s per motion


def take_bvh(minutes: float) -> bytes:
    """A take of ``minutes`` chained from synthetic motions of one skeleton, as BVH bytes."""
    from kinemetric import synth

    n = max(1, round(minutes * 60 * 30 / PIECE_FRAMES))
    parts = [
        synth.generate(KINDS[i % len(KINDS)], seed=i, n_frames=PIECE_FRAMES, proportion_jitter=0)
        for i in range(n)
    ]
    take = synth.SyntheticMotion(
        kind="take",
        skeleton=parts[0].skeleton,
        rotations=np.concatenate([p.rotations for p in parts]),
        root_position=np.concatenate([p.root_position for p in parts]),
        fps=30.0,
    )
    return take.to_bvh().encode()


def _ingest_once(data: bytes, workdir: Path) -> tuple[float, float, Any, Any]:
    """Store ``data`` as a clip and run its ingest job; return (wall s, CPU s, settings, factory).

    The CPU time is the process's (every thread: the worker runs the handler in one of its own).
    """
    from service.core.blobstore import BlobStore
    from service.core.db.base import utcnow
    from service.core.db.engine import make_engine, make_session_factory
    from service.core.db.migrate import upgrade
    from service.core.db.queue import enqueue_ingest
    from service.core.db.repositories import ClipRepository
    from service.core.settings import Settings
    from worker.jobs import ingest
    from worker.loop import Worker

    url = f"sqlite:///{workdir / 'k.db'}"
    upgrade(url)
    settings = Settings(database_url=url, data_dir=workdir / "data", worker_poll_s=0.01)
    factory = make_session_factory(make_engine(url))
    sha, size = BlobStore(settings.blob_dir).put_bytes(data)
    with factory() as s, s.begin():
        clip = ClipRepository(s).add(
            name="take", format="bvh", sha256=sha, size_bytes=size, now=utcnow()
        )
        enqueue_ingest(s, clip, now=clip.created_at, max_attempts=1)
    worker = Worker(settings, factory, "bench", handlers={"ingest": ingest.HANDLER})
    started, cpu = time.perf_counter(), time.process_time()
    assert worker.run_once()
    took, cpu = time.perf_counter() - started, time.process_time() - cpu
    with factory() as s:
        done = ClipRepository(s).get_by_public_id(clip.public_id)
        assert done is not None and done.status == "ready", done and done.error
    return took, cpu, settings, factory


def _index_figures(settings, factory, components: int, hours: float) -> dict[str, float]:
    from service.core.blobstore import BlobStore
    from service.core.index import LoadedModel, SearchIndex

    index = SearchIndex(
        factory,
        lambda row: None,  # type: ignore[arg-type,return-value]  # no model row in this bench
        settings.descriptor,
        blobs=BlobStore(settings.blob_dir),
    )
    snap = index.current()
    out: dict[str, float] = {}
    started = time.perf_counter()
    euclid = snap.windows("euclidean")
    out["euclidean_build_s"] = time.perf_counter() - started
    out["euclidean_mb_per_hour"] = euclid.nbytes / 1e6 / hours
    out["n_features"] = float(snap.feature_scale.shape[0])
    rng = np.random.default_rng(0)
    model = LoadedModel(
        version=1,
        descriptor=snap.descriptor,
        components=rng.standard_normal((components, snap.feature_scale.shape[0])),
        feature_scale=snap.feature_scale,
    )
    from service.core.index import IndexSnapshot

    learned_snap = IndexSnapshot(
        catalog_version=snap.catalog_version,
        descriptor=snap.descriptor,
        model=model,
        feature_scale=model.feature_scale,
        learned=None,
        euclidean=None,
        names=snap.names,
        labels=snap.labels,
        load_windows=index._window_loader(snap.descriptor),
    )
    started = time.perf_counter()
    learned = learned_snap.windows("learned")
    out["learned_build_s"] = time.perf_counter() - started
    out["learned_mb_per_hour"] = learned.nbytes / 1e6 / hours
    out["learned_search_ms"] = _search_ms(learned)
    out["euclidean_search_ms"] = _search_ms(euclid)
    return out


def _search_ms(index: WindowIndex, rounds: int = 20) -> float:
    """Median milliseconds of a k=10 segment search by one of the index's own windows."""
    block = index.block(index.clip_ids[0])
    assert block is not None
    times = []
    for i in range(rounds):
        q = np.asarray(block[3][i * 37 % block[3].shape[0]])
        started = time.perf_counter()
        index.search(q, 10)
        times.append(time.perf_counter() - started)
    return statistics.median(times) * 1e3


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the take")
    parser.add_argument("--rounds", type=int, default=3, help="ingest jobs timed")
    parser.add_argument("--components", type=int, default=64, help="model dims for memory")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from kinemetric.pipeline import extract_features
    from service.core.db.models import ClipWindowSet
    from service.core.features import feature_config

    data = take_bvh(args.minutes)
    hours = args.minutes / 60.0
    load_before = os.getloadavg()
    jobs, bases, job_cpu, base_cpu = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            workdir = Path(tmp) / f"r{r}"
            workdir.mkdir()
            took, cpu, settings, factory = _ingest_once(data, workdir)
            jobs.append(took)
            job_cpu.append(cpu)
            config = feature_config(settings.descriptor, max_frames=settings.max_frames)
            started, cpu = time.perf_counter(), time.process_time()
            extract_features(data, format="bvh", name="take", config=config)
            bases.append(time.perf_counter() - started)
            base_cpu.append(time.process_time() - cpu)
            print(
                f"round {r}: job {took:.2f} s ({job_cpu[-1]:.2f} s CPU), features only "
                f"{bases[-1]:.2f} s ({base_cpu[-1]:.2f} s CPU)",
                flush=True,
            )
        with factory() as s:
            row = s.query(ClipWindowSet).one()
            n_windows, blob_mb = row.n_windows, row.size_bytes / 1e6
        figures = _index_figures(settings, factory, args.components, hours)
    windows = [j - b for j, b in zip(jobs, bases, strict=True)]
    windows_cpu = [j - b for j, b in zip(job_cpu, base_cpu, strict=True)]
    print(
        f"take: {args.minutes:g} min, {len(data) / 1e6:.1f} MB BVH, {n_windows} windows, "
        f"blob {blob_mb:.1f} MB ({blob_mb / hours:.0f} MB per hour of takes)"
    )
    rounds = ", ".join(f"{j:.2f}" for j in jobs)
    print(
        f"ingest job: median {statistics.median(jobs):.2f} s (rounds {rounds}); "
        f"features only: median {statistics.median(bases):.2f} s; "
        f"windows: median {statistics.median(windows):.2f} s "
        f"(rounds {', '.join(f'{w:.2f}' for w in windows)})"
    )
    print(
        f"CPU: job median {statistics.median(job_cpu):.2f} s, features only "
        f"{statistics.median(base_cpu):.2f} s, windows {statistics.median(windows_cpu):.2f} s "
        f"(rounds {', '.join(f'{w:.2f}' for w in windows_cpu)})"
    )
    loads = " -> ".join(f"{a:.2f} {b:.2f} {c:.2f}" for a, b, c in (load_before, os.getloadavg()))
    print(f"load average (1, 5, 15 min) at the start -> at the end: {loads}")
    euclid_mb, euclid_s = figures["euclidean_mb_per_hour"], figures["euclidean_build_s"]
    print(
        f"window index per indexed hour: euclidean ({figures['n_features']:.0f} dims) "
        f"{euclid_mb:.0f} MB, built in {euclid_s:.2f} s; "
        f"learned ({args.components} dims) {figures['learned_mb_per_hour']:.1f} MB, built in "
        f"{figures['learned_build_s']:.2f} s; segment search k=10 median: euclidean "
        f"{figures['euclidean_search_ms']:.1f} ms, learned {figures['learned_search_ms']:.2f} ms "
        f"(over {args.minutes:g} min of windows)"
    )


if __name__ == "__main__":
    main()
