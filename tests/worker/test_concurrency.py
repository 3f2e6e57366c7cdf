"""Several workers over one queue: each job runs once; a dead worker's job is taken over."""

from __future__ import annotations

import collections
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import sqlalchemy as sa

from kinemetric import synth
from service.core.blobstore import BlobStore
from service.core.db.base import utcnow
from service.core.db.engine import make_engine, make_session_factory
from service.core.db.migrate import upgrade
from service.core.db.models import ClipFeatures, Job
from service.core.db.queue import JobQueue, enqueue_ingest
from service.core.db.repositories import ClipRepository
from tests.harness import wait_for
from worker.jobs import FunctionHandler
from worker.loop import Worker

N_JOBS = 120
N_WORKERS = 4
N_PROC_JOBS = 30


def _run_workers(settings, handler, n_workers, until):
    """Start workers, each with its own engine (as separate processes would), until ``until()``."""
    stop = threading.Event()
    workers = [
        Worker(settings, None, f"w{i}", handlers={"ingest": handler}) for i in range(n_workers)
    ]
    threads = [threading.Thread(target=w.run, args=(stop,)) for w in workers]
    for t in threads:
        t.start()
    try:
        wait_for(until, timeout_s=60, interval_s=0.05, what="the workers' condition")
    finally:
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
        # only after the lease ran out (its end, not a wall-clock gap: under load the claim itself
        # can take longer than the gap the test once assumed)
        assert when >= killed.lease_until
        assert queue.complete(killed) is False  # a late completion from the dead one is fenced
    finally:
        engine.dispose()


@pytest.mark.postgres
@pytest.mark.slow
def test_worker_processes_share_the_queue_without_double_claims(postgres_url, tmp_path):
    """Three `python -m worker` processes ingest 30 clips: every job is claimed exactly once."""
    upgrade(postgres_url)
    env = {k: v for k, v in os.environ.items() if not k.startswith("KINEMETRIC_")}
    env.update(
        DATABASE_URL=postgres_url,
        KINEMETRIC_DATA_DIR=str(tmp_path / "var"),
        KINEMETRIC_WORKER_POLL_S="0.05",
        PYTHONPATH=str(Path(__file__).resolve().parents[2]),
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "worker", "-v", "--worker-id", f"proc{i}"],
            env=env,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(3)
    ]
    engine = make_engine(postgres_url)
    try:
        for proc in procs:  # all three are polling before any job exists
            line = ""
            while "started" not in line:
                line = proc.stderr.readline()
                assert line or proc.poll() is None, "worker exited before starting"
        factory = make_session_factory(engine)
        blobs = BlobStore(tmp_path / "var" / "blobs")
        with factory() as s, s.begin():
            for i in range(N_PROC_JOBS):
                bvh = synth.generate("walk", seed=i, n_frames=20).to_bvh()
                sha, size = blobs.put_bytes(bvh.encode())
                clip = ClipRepository(s).add(
                    name=f"walk{i}", format="bvh", sha256=sha, size_bytes=size, now=utcnow()
                )
                enqueue_ingest(s, clip, now=utcnow())

        def settled():
            statuses = _statuses(factory)
            return statuses.get("done", 0) + statuses.get("failed", 0) == N_PROC_JOBS

        wait_for(settled, timeout_s=120, interval_s=0.1, what=f"{N_PROC_JOBS} jobs settled")
        with factory() as s:
            jobs = s.execute(sa.select(Job.status, Job.attempts, Job.worker_id)).all()
            n_features = s.scalar(sa.select(sa.func.count()).select_from(ClipFeatures))
    finally:
        for proc in procs:
            proc.send_signal(signal.SIGTERM)
        codes = [proc.wait(timeout=30) for proc in procs]
        for proc in procs:
            proc.stderr.close()
        engine.dispose()
    assert codes == [0, 0, 0]
    assert {(status, attempts) for status, attempts, _ in jobs} == {("done", 1)}
    assert len(jobs) == N_PROC_JOBS and n_features == N_PROC_JOBS
    assert len({worker for _, _, worker in jobs}) >= 2  # the work was really shared
