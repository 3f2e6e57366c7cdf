from __future__ import annotations

import threading
import time

import pytest

from service.core.db.base import utcnow
from service.core.db.queue import ClaimedJob
from worker.heartbeat import Heartbeat


class FakeQueue:
    def __init__(self, answers):
        self.answers = list(answers)
        self.calls = 0
        self.done = threading.Event()

    def heartbeat(self, job):
        self.calls += 1
        answer = self.answers.pop(0) if self.answers else True
        if not self.answers:
            self.done.set()
        if isinstance(answer, Exception):
            raise answer
        return answer


JOB = ClaimedJob(1, "j_x", "ingest", {}, 1, 3, "w1", utcnow(), None)


def test_beats_until_the_lease_is_lost():
    queue = FakeQueue([True, True, False, True])
    with Heartbeat(queue, JOB, every_s=0.01) as beat:
        assert beat.lost.wait(5)
        beat._thread.join(5)  # the beat ends by itself once the lease is lost
        assert not beat._thread.is_alive()
    assert queue.calls == 3  # no beat after the loss
    assert beat.beats == 3


def test_database_errors_are_retried():
    queue = FakeQueue([ConnectionError("db restarting"), True, True])
    with Heartbeat(queue, JOB, every_s=0.01) as beat:
        assert queue.done.wait(5)
    assert not beat.lost.is_set() and queue.calls >= 3


def test_exit_stops_the_thread_at_once():
    queue = FakeQueue([])
    started = time.monotonic()
    with Heartbeat(queue, JOB, every_s=60):
        pass
    assert time.monotonic() - started < 1 and queue.calls == 0


def test_interval_must_be_positive():
    with pytest.raises(ValueError, match="every_s=0"):
        Heartbeat(FakeQueue([]), JOB, every_s=0)
