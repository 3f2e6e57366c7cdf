"""The embedded worker ingests uploads while a model trains (a lane per kind of work)."""

from __future__ import annotations

import threading
import time

from fastapi.testclient import TestClient

from service.api.app import create_app, embedded_lanes
from service.core.db.queue import JobQueue, JobRepository
from worker.jobs import FunctionHandler


def _status(app, public_id):
    with app.state.session_factory() as s:
        return JobRepository(s).get_by_public_id(public_id).status


def _wait_for(predicate, timeout_s=30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        threading.Event().wait(0.02)
    return False


def test_the_lanes_split_training_from_every_other_kind():
    train, other = embedded_lanes()
    assert train == ("train",) and "ingest" in other and "train" not in other


def test_an_ingest_job_runs_while_a_training_holds_the_train_lane(settings, monkeypatch):
    training, release = threading.Event(), threading.Event()

    def train(ctx):
        training.set()
        release.wait(30)  # a long fit

    handlers = {
        "train": FunctionHandler(train),
        "ingest": FunctionHandler(lambda ctx: None),
    }
    monkeypatch.setattr("worker.loop.default_handlers", lambda: dict(handlers))
    settings = settings.model_copy(update={"embedded_worker": True, "worker_poll_s": 0.02})
    app = create_app(settings)
    queue = JobQueue(app.state.session_factory)
    try:
        with TestClient(app):
            train_job = queue.enqueue("train", {}, max_attempts=1)
            assert training.wait(30)
            ingest_job = queue.enqueue("ingest", {})  # an upload arrives mid-training
            assert _wait_for(lambda: _status(app, ingest_job) == "done")
            assert _status(app, train_job) == "running"
            release.set()
            assert _wait_for(lambda: _status(app, train_job) == "done")
    finally:
        release.set()
