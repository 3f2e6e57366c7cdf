"""Several workers over one queue: each job runs once; a dead worker's job is taken over."""

from __future__ import annotations

import collections
import threading
import time

import sqlalchemy as sa

from service.db.base import utcnow
from service.db.engine import make_engine, make_session_factory
from service.db.models import Job
from service.db.queue import JobQueue
from worker.jobs import FunctionHandler
from worker.loop import Worker

N_JOBS = 120
N_WORKERS = 4


def _run_workers(settings, handler, n_workers, until):
    """Start workers, each with its own engine (as separate processes would), until ``until()``."""
    stop = threading.Event()
    workers = [
        Worker(settings, None, f"w{i}", handlers={"ingest": handler}) for i in range(n_workers)
    ]
    threads = [threading.Thread(target=w.run, args=(stop,)) for w in workers]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 60
    while not until() and time.monotonic() < deadline:
        time.sleep(0.05)
    stop.set()
    for t in threads:
        t.join(timeout=30)
    assert not any(t.is_alive() for t in threads)


def _statuses(session_factory):
    with session_factory() as s:
        return dict(s.execute(sa.select(Job.status, sa.func.count()).group_by(Job.status)).all())


def test_many_workers_never_run_a_job_twice(settings, session_factory):
    queue = JobQueue(session_factory)
    for i in range(N_JOBS):
        queue.enqueue("ingest", {"i": i})
    runs = collections.Counter()
    by_worker = collections.Counter()
    lock = threading.Lock()

    def handle(ctx):
        with lock:
            runs[ctx.job.payload["i"]] += 1
            by_worker[ctx.job.worker_id] += 1
        time.sleep(0.002)  # let the claims interleave

    _run_workers(
        settings,
        FunctionHandler(handle),
        N_WORKERS,
        until=lambda: _statuses(session_factory).get("done", 0) == N_JOBS,
    )
    assert _statuses(session_factory) == {"done": N_JOBS}
    assert sorted(runs) == list(range(N_JOBS))
    assert set(runs.values()) == {1}  # each job executed exactly once
    assert sum(by_worker.values()) == N_JOBS


def test_a_killed_workers_job_is_claimed_again(settings):
    settings = settings.model_copy(update={"worker_lease_s": 0.6})
    engine = make_engine(settings.database_url)
    try:
        factory = make_session_factory(engine)
        queue = JobQueue(factory, lease_s=settings.worker_lease_s)
        public_id = queue.enqueue("ingest", {"i": 0})
        killed = queue.claim("killed-worker")  # claims, then dies: no heartbeat, no completion
        assert killed.public_id == public_id
        claimed_at = utcnow()
        ran = []

        def handle(ctx):
            ran.append((ctx.job.worker_id, ctx.job.attempts, utcnow()))

        _run_workers(
            settings,
            FunctionHandler(handle),
            2,
            until=lambda: _statuses(factory).get("done", 0) == 1,
        )
        assert len(ran) == 1
        worker_id, attempts, when = ran[0]
        assert worker_id != "killed-worker" and attempts == 2
        assert (when - claimed_at).total_seconds() >= 0.5  # only after the lease ran out
        assert queue.complete(killed) is False  # a late completion from the dead one is fenced
    finally:
        engine.dispose()
