from __future__ import annotations

from datetime import timedelta

import pytest
import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError

from service.db.engine import make_engine, make_session_factory
from service.db.migrate import upgrade
from service.db.models import Clip, Job
from service.db.queue import JobQueue, begin_write, enqueue_training
from service.db.repositories import JobRepository


@pytest.fixture
def queue(session_factory, clock):
    return JobQueue(session_factory, clock=clock, lease_s=30, backoff=lambda n: 10.0 * 2 ** (n - 1))


def _job(session_factory, public_id) -> Job:
    with session_factory() as s:
        row = JobRepository(s).get_by_public_id(public_id)
        assert row is not None
        return row


def test_claim_takes_due_jobs_in_run_after_then_id_order(queue, clock):
    later = queue.enqueue("ingest", {"n": 0}, run_after=clock.now + timedelta(seconds=5))
    first = queue.enqueue("ingest", {"n": 1})
    second = queue.enqueue("ingest", {"n": 2})
    a = queue.claim("w1")
    b = queue.claim("w1")
    assert (a.public_id, b.public_id) == (first, second)
    assert queue.claim("w1") is None  # `later` is not due yet
    clock.advance(5)
    c = queue.claim("w2")
    assert c.public_id == later and c.payload == {"n": 0}
    assert c.attempts == 1 and c.worker_id == "w2"
    assert c.lease_until == clock.now + timedelta(seconds=30)


def test_claimed_job_is_running_with_its_lease(queue, session_factory, clock):
    public_id = queue.enqueue("train", {"model_version": 1})
    queue.claim("w1")
    row = _job(session_factory, public_id)
    assert (row.status, row.worker_id, row.attempts) == ("running", "w1", 1)
    assert row.started_at == clock.now
    assert row.lease_until.tzinfo is not None


def test_expired_lease_is_reclaimed_by_another_worker(queue, session_factory, clock):
    public_id = queue.enqueue("ingest", {})
    held = queue.claim("dead-worker")  # claims, then never beats again
    clock.advance(29)
    assert queue.claim("w2") is None  # still leased
    clock.advance(2)
    again = queue.claim("w2")
    assert again.public_id == public_id and again.attempts == 2
    row = _job(session_factory, public_id)
    assert row.worker_id == "w2" and row.last_error == "lease expired"
    # the dead worker's late completion is fenced out
    assert queue.complete(held) is False
    assert _job(session_factory, public_id).status == "running"
    assert queue.complete(again) is True
    assert _job(session_factory, public_id).status == "done"


def test_heartbeat_extends_only_the_holders_lease(queue, session_factory, clock):
    queue.enqueue("ingest", {})
    job = queue.claim("w1")
    clock.advance(20)
    assert queue.heartbeat(job) is True
    clock.advance(20)  # 40 s after the claim, but 20 s after the beat
    assert queue.claim("w2") is None
    clock.advance(11)
    stolen = queue.claim("w2")
    assert stolen is not None
    assert queue.heartbeat(job) is False  # w1 no longer holds it
    assert _job(session_factory, job.public_id).lease_until == stolen.lease_until


def test_retries_back_off_exponentially_then_fail(queue, session_factory, clock):
    public_id = queue.enqueue("ingest", {}, max_attempts=3)
    delays = []
    for attempt in (1, 2):
        job = queue.claim("w1")
        assert job.attempts == attempt
        assert queue.retry(job, f"boom {attempt}") is True
        row = _job(session_factory, public_id)
        assert row.status == "queued" and row.worker_id is None
        delays.append((row.run_after - clock.now).total_seconds())
        assert queue.claim("w1") is None  # not before the backoff
        clock.advance(delays[-1])
    assert delays == [10.0, 20.0]
    job = queue.claim("w1")
    assert job.attempts == 3
    assert queue.fail(job, "boom 3") is True
    row = _job(session_factory, public_id)
    assert (row.status, row.last_error, row.finished_at) == ("failed", "boom 3", clock.now)
    clock.advance(3600)
    assert queue.claim("w1") is None  # failed jobs stay failed


def test_completion_writes_results_only_when_the_fence_holds(queue, session_factory, clock):
    queue.enqueue("ingest", {})
    job = queue.claim("w1")
    clock.advance(31)
    queue.claim("w2")
    written = []
    assert queue.complete(job, lambda session, now: written.append(now)) is False
    assert written == []  # the result of the worker that lost the lease is dropped


def test_results_and_completion_share_one_transaction(queue, session_factory, clock):
    public_id = queue.enqueue("ingest", {})
    job = queue.claim("w1")

    def apply(session, now):
        session.add(Clip(name="x", format="bvh", sha256="a" * 64, size_bytes=1))
        session.flush()
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        queue.complete(job, apply)
    row = _job(session_factory, public_id)
    assert row.status == "running"  # the completion rolled back with the results
    with session_factory() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(Clip)) == 0


def test_progress_is_fenced_and_clipped(queue, session_factory, clock):
    queue.enqueue("train", {})
    job = queue.claim("w1")
    assert queue.progress(job, 0.5, "half") is True
    row = _job(session_factory, job.public_id)
    assert (row.progress, row.progress_message) == (0.5, "half")
    assert queue.progress(job, 7.0) is True
    assert _job(session_factory, job.public_id).progress == 1.0
    assert queue.progress(job.__class__(**{**job.__dict__, "worker_id": "other"}), 0.1) is False


def test_release_gives_the_job_back_without_counting_the_attempt(queue, session_factory):
    public_id = queue.enqueue("ingest", {})
    job = queue.claim("w1")
    assert queue.release(job) is True
    row = _job(session_factory, public_id)
    assert (row.status, row.attempts, row.worker_id) == ("queued", 0, None)
    assert queue.claim("w2").attempts == 1


def test_only_one_training_job_can_be_pending(session_factory, clock):
    with session_factory() as s, s.begin():
        job, model = enqueue_training(s, now=clock.now, descriptor="vgpd@1", params={"beta_g": 0.3})
        assert job.payload == {
            "model_version": 1,
            "params": {"beta_g": 0.3},
            "activate": "auto",
            "trigger": "admin",
        }
        assert (model.version, model.status, model.job_id) == (1, "training", job.id)
        assert (model.snapshot_at, model.snapshot_clips) == (clock.now, 0)
    with pytest.raises(IntegrityError), session_factory() as s, s.begin():
        enqueue_training(s, now=clock.now, descriptor="vgpd@1")
    with session_factory() as s, s.begin():  # once it ends, the next one is accepted
        s.execute(sa.update(Job).values(status="done"))
    with session_factory() as s, s.begin():
        job, model = enqueue_training(s, now=clock.now, descriptor="vgpd@1", activate="never")
        assert model.version == 2 and job.payload["activate"] == "never"
    with pytest.raises(ValueError, match="activate='sometimes'"), session_factory() as s:
        enqueue_training(s, now=clock.now, descriptor="vgpd@1", activate="sometimes")


def test_sqlite_claim_takes_the_write_lock_at_begin(tmp_path, clock):
    url = f"sqlite:///{tmp_path / 'k.db'}"
    upgrade(url)
    engine = make_engine(url)
    statements = []
    sa.event.listen(
        engine, "before_cursor_execute", lambda c, cur, stmt, *a: statements.append(stmt)
    )
    try:
        queue = JobQueue(make_session_factory(engine), clock=clock)
        queue.enqueue("ingest", {})
        statements.clear()
        assert queue.claim("w1") is not None
    finally:
        engine.dispose()
    assert statements[0] == "BEGIN IMMEDIATE"
    assert statements[1].lstrip().upper().startswith("UPDATE JOB")
    assert [s for s in statements if not s.startswith(("BEGIN", "COMMIT"))] == [statements[1]]


def test_begin_write_commits_and_rolls_back(session_factory):
    with session_factory() as s, begin_write(s):
        s.add(Clip(name="x", format="bvh", sha256="b" * 64, size_bytes=1))
    with pytest.raises(ZeroDivisionError), session_factory() as s, begin_write(s):
        s.add(Clip(name="y", format="bvh", sha256="c" * 64, size_bytes=1))
        s.flush()
        1 / 0  # noqa: B018
    with session_factory() as s:
        assert s.scalars(sa.select(Clip.name)).all() == ["x"]
