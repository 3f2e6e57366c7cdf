"""Worker lanes (kinds), cancellation seen by a running worker, and per-kind job timeouts."""

from __future__ import annotations

import threading

import sqlalchemy as sa

from service.core.db.base import utcnow
from service.core.db.models import Clip
from service.core.db.queue import JobQueue, JobRepository
from worker.jobs import FunctionHandler
from worker.loop import Worker


def _row(session_factory, public_id):
    with session_factory() as s:
        return JobRepository(s).get_by_public_id(public_id)


def _enqueue(session_factory, kind="ingest", **kw):
    return JobQueue(session_factory).enqueue(kind, {}, **kw)


def _cancel(session_factory, public_id):
    with session_factory() as s, s.begin():
        repo = JobRepository(s)
        assert repo.cancel(
            repo.get_by_public_id(public_id).id, "cancelled by an admin", now=utcnow()
        )


def _late_clip(session, now):
    session.add(Clip(name="late", format="bvh", sha256="f" * 64, size_bytes=1))


def _clips(session_factory):
    with session_factory() as s:
        return s.scalar(sa.select(sa.func.count()).select_from(Clip))


def test_a_lane_claims_only_its_kinds(settings, session_factory):
    train = _enqueue(session_factory, kind="train")  # first in line
    ingest = _enqueue(session_factory, kind="ingest")
    ran = []
    handlers = {
        k: FunctionHandler(lambda ctx: ran.append(ctx.job.kind)) for k in ("ingest", "train")
    }
    ingest_lane = Worker(settings, session_factory, "wi", handlers=handlers, kinds=("ingest",))
    assert ingest_lane.run_once() is True and ingest_lane.run_once() is False
    assert ran == ["ingest"]
    assert _row(session_factory, ingest).status == "done"
    assert _row(session_factory, train).status == "queued"
    train_lane = Worker(settings, session_factory, "wt", handlers=handlers, kinds=("train",))
    assert train_lane.run_once() is True and ran == ["ingest", "train"]


def test_a_running_job_cancelled_stops_at_its_next_progress_and_writes_nothing(
    settings, session_factory
):
    public_id = _enqueue(session_factory)
    steps = []

    def handle(ctx):
        ctx.progress(0.1, "step 1")
        steps.append(1)
        _cancel(session_factory, public_id)  # an admin, meanwhile
        ctx.progress(0.2, "step 2")
        steps.append(2)  # never reached
        return _late_clip

    worker = Worker(settings, session_factory, "w1", handlers={"ingest": FunctionHandler(handle)})
    assert worker.run_once() is True
    assert steps == [1]
    row = _row(session_factory, public_id)
    assert (row.status, row.last_error) == ("cancelled", "cancelled by an admin")
    assert _clips(session_factory) == 0


def test_a_cancel_reaches_a_handler_that_reports_nothing_through_the_heartbeat(
    settings, session_factory
):
    settings = settings.model_copy(update={"worker_lease_s": 0.3})  # a beat every 0.1 s
    public_id = _enqueue(session_factory)
    cancelled, released = threading.Event(), threading.Event()

    def handle(ctx):
        _cancel(session_factory, public_id)
        cancelled.set()
        ctx.lease_lost.wait(10)  # the handler's own loop, checking only the event
        ctx.check_interrupted()
        released.set()  # never reached: check_interrupted raised
        return _late_clip

    worker = Worker(settings, session_factory, "w1", handlers={"ingest": FunctionHandler(handle)})
    worker.run_once()
    assert cancelled.is_set() and not released.is_set()
    assert _row(session_factory, public_id).status == "cancelled"
    assert _clips(session_factory) == 0


def test_a_hanging_handler_is_failed_at_its_kinds_timeout_and_its_result_dropped(
    settings, session_factory
):
    settings = settings.model_copy(update={"ingest_timeout_s": 0.3, "worker_lease_s": 0.6})
    public_id = _enqueue(session_factory, max_attempts=3)
    failures, hang = [], threading.Event()

    def handle(ctx):
        hang.wait(30)  # hangs: no progress, no check
        return _late_clip

    handler = FunctionHandler(handle, failed=lambda s, job, err, now: failures.append(err))
    worker = Worker(settings, session_factory, "w1", handlers={"ingest": handler})
    try:
        assert worker.run_once() is True  # returns although the handler still hangs
        row = _row(session_factory, public_id)
        message = (
            "timed out: still running after 0.3 s, the limit for ingest jobs "
            "(KINEMETRIC_INGEST_TIMEOUT_S=0.3)"
        )
        assert (row.status, row.attempts, row.last_error) == ("failed", 1, message)
        assert failures == [message]  # the clip is failed with it (not retried)
        assert [t.is_alive() for t in worker.abandoned] == [True]
        other = _enqueue(session_factory)
        quick = Worker(
            settings, session_factory, "w1", handlers={"ingest": FunctionHandler(lambda c: None)}
        )
        assert quick.run_once() is True and _row(session_factory, other).status == "done"
    finally:
        hang.set()
    worker.abandoned[0].join(10)
    assert _clips(session_factory) == 0  # what the abandoned handler returned is never written
    assert _row(session_factory, public_id).status == "failed"


def test_a_training_past_its_timeout_stops_at_its_next_progress(settings, session_factory):
    settings = settings.model_copy(update={"train_timeout_s": 0.2, "worker_lease_s": 30})
    public_id = _enqueue(session_factory, kind="train", max_attempts=1)
    steps = []

    def handle(ctx):
        for i in range(1000):
            ctx.lease_lost.wait(0.05)  # a fit step
            ctx.progress(i / 1000, f"step {i}")
            steps.append(i)
        return _late_clip

    worker = Worker(settings, session_factory, "w1", handlers={"train": FunctionHandler(handle)})
    worker.run_once()
    row = _row(session_factory, public_id)
    assert row.status == "failed" and "(KINEMETRIC_TRAIN_TIMEOUT_S=0.2)" in row.last_error
    assert worker.abandoned == []  # it stopped by itself within the grace
    assert len(steps) < 1000 and _clips(session_factory) == 0
