from __future__ import annotations

import os
import threading

import sqlalchemy as sa

from service.core.db.models import Clip, Job
from service.core.db.queue import JobQueue, JobRepository
from tests.harness import wait_for
from worker.jobs import FatalJobError, FunctionHandler, JobInterrupted, RetryLater
from worker.loop import Worker


def _row(session_factory, public_id) -> Job:
    with session_factory() as s:
        row = JobRepository(s).get_by_public_id(public_id)
        assert row is not None
        return row


def _worker(settings, session_factory, clock, worker_id="w1", **handlers):
    return Worker(settings, session_factory, worker_id, handlers=handlers, clock=clock)


def _enqueue(session_factory, clock, kind="ingest", payload=None, max_attempts=3):
    queue = JobQueue(session_factory, clock=clock)
    return queue.enqueue(kind, payload or {}, max_attempts=max_attempts)


def test_run_once_completes_and_writes_the_result_with_the_completion(
    settings, session_factory, clock
):
    public_id = _enqueue(session_factory, clock, payload={"name": "walk"})
    seen = []

    def handle(ctx):
        seen.append(ctx.job.payload["name"])
        ctx.progress(0.5, "halfway")

        def apply(session, now):
            session.add(
                Clip(
                    name=ctx.job.payload["name"],
                    format="bvh",
                    sha256="d" * 64,
                    size_bytes=1,
                    created_at=now,
                    updated_at=now,
                )
            )

        return apply

    worker = _worker(settings, session_factory, clock, ingest=FunctionHandler(handle))
    assert worker.run_once() is True
    assert worker.run_once() is False  # queue empty
    row = _row(session_factory, public_id)
    assert (row.status, row.progress, row.attempts, row.finished_at) == ("done", 1.0, 1, clock.now)
    assert seen == ["walk"]
    with session_factory() as s:
        assert s.scalars(sa.select(Clip.name)).all() == ["walk"]


def test_transient_errors_retry_with_backoff_then_fail_with_the_error(
    settings, session_factory, clock
):
    public_id = _enqueue(session_factory, clock, max_attempts=3)
    failures = []

    def handle(ctx):
        raise OSError(f"disk hiccup {ctx.job.attempts}")

    handler = FunctionHandler(handle, failed=lambda s, job, err, now: failures.append(err))
    worker = _worker(settings, session_factory, clock, ingest=handler)
    assert worker.run_once() is True
    row = _row(session_factory, public_id)
    assert row.status == "queued" and row.last_error == "OSError: disk hiccup 1"
    assert (row.run_after - clock.now).total_seconds() == 10  # job_backoff_s
    assert worker.run_once() is False
    clock.advance(10)
    assert worker.run_once() is True
    assert (_row(session_factory, public_id).run_after - clock.now).total_seconds() == 20
    clock.advance(20)
    assert worker.run_once() is True
    row = _row(session_factory, public_id)
    assert (row.status, row.attempts, row.last_error) == ("failed", 3, "OSError: disk hiccup 3")
    assert failures == ["OSError: disk hiccup 3"]  # the handler recorded the final failure once


def test_fatal_error_fails_at_once_and_records_the_consequence(settings, session_factory, clock):
    public_id = _enqueue(session_factory, clock, max_attempts=5)
    failures = []

    def handle(ctx):
        raise FatalJobError("walk.bvh:12:3: expected 6 channel values, got 5")

    handler = FunctionHandler(handle, failed=lambda s, job, err, now: failures.append(job.id))
    _worker(settings, session_factory, clock, ingest=handler).run_once()
    row = _row(session_factory, public_id)
    assert (row.status, row.attempts) == ("failed", 1)
    assert row.last_error == "walk.bvh:12:3: expected 6 channel values, got 5"
    assert failures == [row.id]


def test_retry_later_uses_its_own_delay(settings, session_factory, clock):
    public_id = _enqueue(session_factory, clock)

    def handle(ctx):
        raise RetryLater("skeleton blob not there yet", delay_s=3)

    _worker(settings, session_factory, clock, ingest=FunctionHandler(handle)).run_once()
    row = _row(session_factory, public_id)
    assert row.status == "queued" and row.last_error == "skeleton blob not there yet"
    assert (row.run_after - clock.now).total_seconds() == 3


def test_lost_lease_drops_the_result(settings, session_factory, clock):
    public_id = _enqueue(session_factory, clock)
    other = JobQueue(session_factory, clock=clock, lease_s=30)

    def handle(ctx):
        clock.advance(31)  # the handler stalls past its lease: another worker takes over
        assert other.claim("w2") is not None
        return lambda session, now: session.add(
            Clip(name="late", format="bvh", sha256="e" * 64, size_bytes=1)
        )

    _worker(settings, session_factory, clock, ingest=FunctionHandler(handle)).run_once()
    row = _row(session_factory, public_id)
    assert (row.status, row.worker_id) == ("running", "w2")
    with session_factory() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(Clip)) == 0


def test_progress_after_the_lease_was_lost_stops_the_handler(settings, session_factory, clock):
    public_id = _enqueue(session_factory, clock)
    other = JobQueue(session_factory, clock=clock, lease_s=30)
    steps = []

    def handle(ctx):
        clock.advance(31)
        other.claim("w2")
        ctx.progress(0.1, "step 1")
        steps.append("went on")  # never reached

    _worker(settings, session_factory, clock, ingest=FunctionHandler(handle)).run_once()
    assert steps == []
    assert _row(session_factory, public_id).worker_id == "w2"


def test_stop_releases_an_interruptible_job(settings, session_factory, clock):
    public_id = _enqueue(session_factory, clock, kind="train")
    stop = threading.Event()

    def handle(ctx):
        stop.set()  # SIGTERM arrives during the work
        ctx.progress(0.3, "grid 1/9")
        raise AssertionError("progress should have interrupted the job")

    worker = _worker(settings, session_factory, clock, train=FunctionHandler(handle))
    assert worker.run_once(stop) is True
    row = _row(session_factory, public_id)
    assert (row.status, row.attempts, row.worker_id) == ("queued", 0, None)


def test_job_interrupted_raised_by_a_handler_releases_it(settings, session_factory, clock):
    public_id = _enqueue(session_factory, clock)

    def handle(ctx):
        raise JobInterrupted("shutting down")

    _worker(settings, session_factory, clock, ingest=FunctionHandler(handle)).run_once()
    assert _row(session_factory, public_id).status == "queued"


def test_unknown_kind_fails_the_job(settings, session_factory, clock):
    public_id = _enqueue(session_factory, clock, kind="train")
    _worker(settings, session_factory, clock).run_once()
    row = _row(session_factory, public_id)
    assert row.status == "failed" and row.last_error == "no handler for job kind 'train'"


def test_reclaimed_job_with_no_attempts_left_fails_instead_of_running(
    settings, session_factory, clock
):
    public_id = _enqueue(session_factory, clock, max_attempts=1)
    queue = JobQueue(session_factory, clock=clock, lease_s=30)
    queue.claim("killed")  # the only attempt: its worker dies
    clock.advance(31)
    ran = []
    handler = FunctionHandler(lambda ctx: ran.append(1))
    _worker(settings, session_factory, clock, ingest=handler).run_once()
    row = _row(session_factory, public_id)
    assert ran == [] and row.status == "failed" and "lease expired" in row.last_error


def test_heartbeat_keeps_a_long_job_leased(settings, session_factory):
    settings = settings.model_copy(update={"worker_lease_s": 0.3})
    public_id = _enqueue(
        session_factory, clock=None or __import__("service.core.db.base").core.db.base.utcnow
    )
    leases = []

    def renewed_three_times():
        leases.append(_row(session_factory, public_id).lease_until)
        return len(set(leases)) >= 3

    def handle(ctx):  # a job that runs until its lease was renewed three times
        wait_for(renewed_three_times, timeout_s=30, interval_s=0.05, what="3 lease renewals")

    worker = Worker(settings, session_factory, "w1", handlers={"ingest": FunctionHandler(handle)})
    worker.run_once()
    assert _row(session_factory, public_id).status == "done"
    assert len(set(leases)) >= 3  # renewed every lease/3 while the handler ran


def test_run_stops_when_the_event_is_set(settings, session_factory, clock):
    for i in range(3):
        _enqueue(session_factory, clock, payload={"i": i})
    done = []
    stop = threading.Event()

    def handle(ctx):
        done.append(ctx.job.payload["i"])
        if len(done) == 3:
            stop.set()

    worker = _worker(settings, session_factory, clock, ingest=FunctionHandler(handle))
    thread = threading.Thread(target=worker.run, args=(stop,))
    thread.start()
    thread.join(timeout=10)
    assert not thread.is_alive()
    assert done == [0, 1, 2]


def test_database_errors_do_not_end_the_loop(settings, clock):
    calls = []

    class BrokenQueue:
        def claim(self, worker_id, **_lane):
            calls.append(worker_id)
            if len(calls) == 1:
                raise sa.exc.OperationalError("SELECT", {}, Exception("server closed"))
            stop.set()

    stop = threading.Event()
    worker = Worker(settings, None, "w1", handlers={}, clock=clock)
    worker.queue = BrokenQueue()
    worker.run(stop)
    assert calls == ["w1", "w1"]


def test_default_worker_id_names_host_and_process(settings, session_factory):
    worker = Worker(settings, session_factory)
    assert f":{os.getpid()}:" in worker.worker_id


def test_running_out_of_memory_fails_at_once_without_a_retry(settings, session_factory, clock):
    """Issue 10 item 2: a MemoryError was retried 3 times, blocking the worker ~2 minutes."""
    public_id = _enqueue(session_factory, clock, max_attempts=3)
    failures = []

    def handle(ctx):
        raise MemoryError("Unable to allocate 5.02 GiB for an array")

    handler = FunctionHandler(handle, failed=lambda s, job, err, now: failures.append(err))
    worker = _worker(settings, session_factory, clock, ingest=handler)
    worker.run_once()
    assert worker.run_once() is False  # nothing queued for a retry
    row = _row(session_factory, public_id)
    assert (row.status, row.attempts) == ("failed", 1)
    assert row.last_error.startswith("ran out of memory") and "not retried" in row.last_error
    assert failures == [row.last_error]
