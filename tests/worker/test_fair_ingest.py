"""Fair ingest: a big zip queued first does not make everyone else wait for all of it.

Jobs of one request share a batch id and take consecutive ranks from the lowest rank still
waiting; the claim takes the lowest rank first (``JobRepository.claim``), still one fenced
statement (``FOR UPDATE SKIP LOCKED`` on Postgres, ``BEGIN IMMEDIATE`` on SQLite).
"""

from __future__ import annotations

import collections
import threading
import time

import sqlalchemy as sa

from service.api.services.clips import ClipUpload, store_upload, store_uploads
from service.core.blobstore import BlobStore
from service.core.db.models import Job
from service.core.db.queue import JobQueue
from tests.harness import wait_for
from tests.service.helpers import ASF, amc_bytes, bvh_bytes
from worker.jobs import FunctionHandler
from worker.loop import Worker

N_ZIP = 40


def _zip_uploads(n: int, tag: int = 0) -> list[ClipUpload]:
    return [
        ClipUpload(
            data=amc_bytes(1000 * tag + i),
            format="amc",
            name=f"z{tag}-{i}",
            label=None,
            skeleton=ASF,
        )
        for i in range(n)
    ]


def _single(tag: int) -> ClipUpload:
    return ClipUpload(data=bvh_bytes(tag), format="bvh", name=f"single{tag}", label=None)


def _store(settings, session_factory, uploads):
    blobs = BlobStore(settings.blob_dir)
    with session_factory() as session:
        return [clip.id for clip, _ in store_uploads(session, blobs, settings, uploads)]


def _claim_names(queue: JobQueue, session_factory, n: int) -> list[str]:
    """Claim ``n`` jobs and return their clips' names, in claim order."""
    from service.core.db.models import Clip

    names = []
    for _ in range(n):
        job = queue.claim("w1")
        assert job is not None
        with session_factory() as s:
            names.append(s.get(Clip, job.clip_id).name)
    return names


def test_a_single_upload_after_a_big_zip_is_ingested_after_at_most_one_zip_job(
    settings, session_factory
):
    _store(settings, session_factory, _zip_uploads(N_ZIP))
    _store(settings, session_factory, [_single(1)])
    order = _claim_names(JobQueue(session_factory), session_factory, 3)
    assert "single1" in order[:2], order  # it used to come after all 40 of the zip's jobs
    with session_factory() as s:
        batches = s.execute(sa.select(Job.batch_id, sa.func.count()).group_by(Job.batch_id)).all()
    assert sorted(n for _, n in batches) == [1, N_ZIP]  # the zip's jobs share one batch id


def test_the_worker_ingests_the_single_upload_among_the_first_of_a_big_zip(
    settings, session_factory
):
    """Through the real worker loop: the order in which the handler sees the clips."""
    from service.core.db.models import Clip

    _store(settings, session_factory, _zip_uploads(N_ZIP))
    blobs = BlobStore(settings.blob_dir)
    with session_factory() as session:
        single = store_upload(session, blobs, settings, _single(2))[0]
    seen: list[int] = []

    def handle(ctx):
        seen.append(ctx.job.clip_id)

    stop = threading.Event()
    worker = Worker(settings, None, "w-fair", handlers={"ingest": FunctionHandler(handle)})
    thread = threading.Thread(target=worker.run, args=(stop,))
    thread.start()
    wait_for(lambda: len(seen) >= N_ZIP + 1, timeout_s=60, what=f"{N_ZIP + 1} ingests")
    stop.set()
    thread.join(timeout=30)
    with session_factory() as s:
        single_id = s.scalars(sa.select(Clip.id).where(Clip.public_id == single.id)).one()
    assert len(seen) == N_ZIP + 1
    assert seen.index(single_id) <= 1, seen.index(single_id)


def test_two_zips_are_served_round_robin_from_where_the_first_one_stands(settings, session_factory):
    queue = JobQueue(session_factory)
    _store(settings, session_factory, _zip_uploads(10, tag=1))
    assert _claim_names(queue, session_factory, 4) == [f"z1-{i}" for i in range(4)]
    _store(settings, session_factory, _zip_uploads(10, tag=2))  # arrives when z1 is at rank 4
    order = _claim_names(queue, session_factory, 8)
    assert order == ["z1-4", "z2-0", "z1-5", "z2-1", "z1-6", "z2-2", "z1-7", "z2-3"]


def test_a_stream_of_single_uploads_does_not_starve_a_zip(settings, session_factory):
    """Each single takes the lowest waiting rank, i.e. its turn beside the zip's next job."""
    queue = JobQueue(session_factory)
    _store(settings, session_factory, _zip_uploads(10, tag=3))
    order = []
    for i in range(6):
        _store(settings, session_factory, [_single(100 + i)])
        order += _claim_names(queue, session_factory, 2)
    assert sum(name.startswith("z3-") for name in order) == 6
    assert sum(name.startswith("single") for name in order) == 6


def test_workers_never_claim_a_job_twice_across_batches(settings, session_factory):
    """The fenced claim stays exact with the fair order: 4 workers, 3 batches of 30 jobs."""
    queue = JobQueue(session_factory)
    for batch in range(3):
        with session_factory() as s, s.begin():
            from service.core.db.queue import JobRepository

            repo = JobRepository(s)
            base = repo.next_rank(now=queue.clock())
            for i in range(30):
                repo.enqueue(
                    "ingest",
                    {"i": 100 * batch + i},
                    now=queue.clock(),
                    batch_id=f"b_{batch}",
                    batch_rank=base + i,
                )
    runs = collections.Counter()
    lock = threading.Lock()

    def handle(ctx):
        with lock:
            runs[ctx.job.payload["i"]] += 1
        time.sleep(0.002)

    stop = threading.Event()
    workers = [
        Worker(settings, None, f"w{i}", handlers={"ingest": FunctionHandler(handle)})
        for i in range(4)
    ]
    threads = [threading.Thread(target=w.run, args=(stop,)) for w in workers]
    for t in threads:
        t.start()

    def all_done():
        with session_factory() as s:
            return s.scalar(sa.select(sa.func.count()).where(Job.status == "done")) == 90

    # once every job is done none can be claimed again: a double claim shows as a second run
    wait_for(all_done, timeout_s=60, interval_s=0.05, what="90 ingest jobs done")
    stop.set()
    for t in threads:
        t.join(timeout=30)
    assert len(runs) == 90 and set(runs.values()) == {1}
    with session_factory() as s:
        statuses = s.execute(sa.select(Job.status, sa.func.count()).group_by(Job.status)).all()
    assert dict(statuses) == {"done": 90}
