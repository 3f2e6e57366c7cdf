"""Job handlers and what they share: the context they run in and the errors they raise.

A handler has two methods. ``run(ctx)`` does the work outside any transaction (parse, extract,
fit) and returns an :data:`~service.core.db.queue.Apply`, ``apply(session, now)``, that writes the
results; the worker runs it in the transaction that marks the job done, fenced by the lease, so a
worker that lost its job writes nothing. ``on_failed(session, job, error, now)`` records the
consequences when the job ends ``failed`` (the clip or the model is marked failed with the error).

Handlers raise :class:`FatalJobError` for a failure that retrying cannot fix (a file that does not
parse), :class:`RetryLater` to ask for another attempt, and any other exception counts as a
transient failure, retried with backoff until the job's attempts are used up.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from functools import cached_property
from typing import Protocol

from sqlalchemy.orm import Session, sessionmaker

from service.core.blobstore import BlobStore
from service.core.db.enums import JobKind
from service.core.db.queue import Apply, ClaimedJob, Clock, JobQueue
from service.core.modelstore import ModelStore
from service.core.settings import Settings

__all__ = [
    "FatalJobError",
    "FunctionHandler",
    "Handler",
    "JobContext",
    "JobError",
    "JobInterrupted",
    "LeaseLost",
    "RetryLater",
    "default_handlers",
]


class JobError(Exception):
    """Root of the errors a handler raises on purpose."""


class FatalJobError(JobError):
    """The job cannot succeed: it ends ``failed`` at once with this message."""


class RetryLater(JobError):
    """Ask for another attempt, after ``delay_s`` or the backoff of the attempts made.

    Parameters
    ----------
    message : str
        Why, kept as the job's ``last_error``.
    delay_s : float, optional
        Seconds to wait; the queue's backoff when None.
    """

    def __init__(self, message: str, *, delay_s: float | None = None) -> None:
        super().__init__(message)
        self.delay_s = delay_s


class JobInterrupted(JobError):
    """The worker is stopping: the job is given back to the queue unfinished."""


class LeaseLost(JobInterrupted):
    """Another worker holds the job now: stop working on it and write nothing."""


@dataclass
class JobContext:
    """What a handler gets: its job, the settings, storage and a way to report progress.

    Attributes
    ----------
    job : ClaimedJob
        The claimed job.
    settings : Settings
        Service settings.
    session_factory : sessionmaker
        For the handler's own reads (writes go through the returned ``apply``).
    queue : JobQueue
        The queue the job came from (progress is fenced through it).
    clock : callable
        Current time.
    stop : threading.Event
        Set when the worker is asked to stop.
    lease_lost : threading.Event
        Set when the job is no longer this handler's: the heartbeat's fenced update failed
        (another worker took it over, or an admin cancelled it), or it ran past its timeout.
    """

    job: ClaimedJob
    settings: Settings
    session_factory: sessionmaker[Session]
    queue: JobQueue
    clock: Clock
    stop: threading.Event = field(default_factory=threading.Event)
    lease_lost: threading.Event = field(default_factory=threading.Event)

    @cached_property
    def blobs(self) -> BlobStore:
        """The blob store under ``settings.data_dir``."""
        return BlobStore(self.settings.blob_dir)

    @cached_property
    def models(self) -> ModelStore:
        """The model-file store under ``settings.data_dir``."""
        return ModelStore(self.settings.model_dir)

    def check_interrupted(self) -> None:
        """Raise when the job should not go on.

        Raises
        ------
        LeaseLost
            When the job is no longer this worker's (taken over, cancelled or timed out).
        JobInterrupted
            When the worker is stopping.
        """
        if self.lease_lost.is_set():
            raise LeaseLost(f"job {self.job.public_id}: lease lost")
        if self.stop.is_set():
            raise JobInterrupted(f"job {self.job.public_id}: worker stopping")

    def progress(self, fraction: float, message: str | None = None) -> None:
        """Record progress in 0..1, and stop the work when it should not go on.

        Raises
        ------
        LeaseLost, JobInterrupted
            See :meth:`check_interrupted`.
        """
        self.check_interrupted()
        if not self.queue.progress(self.job, fraction, message):
            self.lease_lost.set()
            raise LeaseLost(f"job {self.job.public_id}: lease lost")


class Handler(Protocol):
    """What the worker calls for one kind of job."""

    def run(self, ctx: JobContext) -> Apply | None:
        """Do the work; return what to write when the job completes (None: nothing)."""
        ...

    def on_failed(self, session: Session, job: ClaimedJob, error: str, now: datetime) -> None:
        """Record the consequences of the job ending ``failed``."""
        ...


@dataclass(frozen=True)
class FunctionHandler:
    """A handler made of plain functions (tests, small jobs).

    Attributes
    ----------
    func : callable
        ``func(ctx) -> Apply | None``.
    failed : callable, optional
        ``failed(session, job, error, now)``.
    """

    func: Callable[[JobContext], Apply | None]
    failed: Callable[[Session, ClaimedJob, str, datetime], None] | None = None

    def run(self, ctx: JobContext) -> Apply | None:
        """Call ``func``."""
        return self.func(ctx)

    def on_failed(self, session: Session, job: ClaimedJob, error: str, now: datetime) -> None:
        """Call ``failed`` when given."""
        if self.failed is not None:
            self.failed(session, job, error, now)


def default_handlers() -> dict[str, Handler]:
    """Return the handlers of the product's job kinds (imported here, on first use)."""
    from worker.jobs import ingest, reindex, train

    return {
        JobKind.INGEST: ingest.HANDLER,
        JobKind.TRAIN: train.HANDLER,
        JobKind.REINDEX: reindex.HANDLER,
    }
