"""The job queue as use cases: each call is one transaction of its own.

:class:`JobQueue` is what a worker talks to: claim, heartbeat, progress, and the three ways a
claimed job ends (complete, retry, fail) or is given back (release). Every call after the claim is
fenced by the worker id, so a worker whose lease expired and was taken over changes nothing: its
completion, with the results written in the same transaction, is dropped.

The enqueue helpers (:func:`enqueue_ingest`, :func:`enqueue_training`) take the caller's session
instead, so that the API inserts a clip and its job, or a model row and its train job, in one
transaction.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Collection, Iterator, Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Literal

from sqlalchemy.orm import Session, sessionmaker

from service.db.base import utcnow
from service.db.engine import SQLITE_BEGIN_OPTION
from service.db.models import Clip, Job, Model
from service.db.repositories import ClipRepository, JobRepository, ModelRepository

__all__ = [
    "ACTIVATE_RULES",
    "TRAIN_TRIGGERS",
    "Apply",
    "ClaimedJob",
    "Clock",
    "JobQueue",
    "begin_write",
    "enqueue_ingest",
    "enqueue_reindex",
    "enqueue_training",
    "training_shortfall",
]

MIN_CLIPS_PER_CLASS = 2
"""Labeled clips a class needs before it counts for training (one to fit, one to validate)."""

log = logging.getLogger(__name__)

#: Returns the current time, timezone-aware (tests pass a frozen one).
Clock = Callable[[], datetime]
#: Writes a job's results, or the consequences of its failure, in the transaction that ends it.
Apply = Callable[[Session, datetime], None]

ACTIVATE_RULES = ("auto", "always", "never")
#: Who queued a train job (its payload's ``trigger``).
TRAIN_TRIGGERS = ("admin", "reindex", "auto")


@contextlib.contextmanager
def begin_write(session: Session) -> Iterator[Session]:
    """Begin a transaction that will write, taking SQLite's write lock at BEGIN.

    A deferred SQLite transaction that reads and then writes fails at once with "database is
    locked" when another writer committed in between; ``BEGIN IMMEDIATE`` waits for the lock
    (busy timeout) instead. On Postgres this is a plain ``session.begin()``.

    Parameters
    ----------
    session : Session
        A session with no transaction in progress.

    Yields
    ------
    Session
        The same session, inside the transaction (committed on exit, rolled back on error).
    """
    with session.begin():
        if session.get_bind().dialect.name == "sqlite":
            session.connection(execution_options={SQLITE_BEGIN_OPTION: "IMMEDIATE"})
        yield session


@dataclass(frozen=True)
class ClaimedJob:
    """A job as its worker holds it: plain values, safe to pass between threads.

    Attributes
    ----------
    id : int
        Internal primary key.
    public_id : str
        ``"j_…"``.
    kind : str
        ``"ingest"``, ``"train"`` or ``"reindex"``.
    payload : dict
        What the job is about (see the handlers in ``worker.jobs``).
    attempts, max_attempts : int
        This attempt's number (from 1) and the budget.
    worker_id : str
        The holder.
    lease_until : datetime
        End of the lease at claim time.
    clip_id : int or None
        The clip of an ingest job.
    """

    id: int
    public_id: str
    kind: str
    payload: dict[str, Any]
    attempts: int
    max_attempts: int
    worker_id: str
    lease_until: datetime
    clip_id: int | None

    @classmethod
    def from_row(cls, job: Job) -> ClaimedJob:
        """Copy the values of a claimed row."""
        if job.worker_id is None or job.lease_until is None:
            raise ValueError(f"job {job.public_id} is not claimed (no worker or lease)")
        return cls(
            id=job.id,
            public_id=job.public_id,
            kind=job.kind,
            payload=dict(job.payload or {}),
            attempts=job.attempts,
            max_attempts=job.max_attempts,
            worker_id=job.worker_id,
            lease_until=job.lease_until,
            clip_id=job.clip_id,
        )


class JobQueue:
    """Claim and settle jobs, one transaction per call.

    Parameters
    ----------
    session_factory : sessionmaker
        Factory of sessions on the service database.
    clock : callable, optional
        Current time (aware); :func:`~service.db.base.utcnow` by default.
    lease_s : float
        Length of a lease, renewed by each heartbeat.
    backoff : callable, optional
        ``backoff(attempts) -> seconds`` before a failed job runs again; ``2 ** (attempts - 1)``
        seconds by default (``Settings.backoff_s`` in the worker).
    """

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        *,
        clock: Clock = utcnow,
        lease_s: float = 60.0,
        backoff: Callable[[int], float] | None = None,
    ) -> None:
        self.session_factory = session_factory
        self.clock = clock
        self.lease_s = float(lease_s)
        self.backoff = backoff or (lambda attempts: float(2 ** max(attempts - 1, 0)))

    def enqueue(
        self,
        kind: str,
        payload: Mapping[str, Any],
        *,
        max_attempts: int = 3,
        run_after: datetime | None = None,
        clip_id: int | None = None,
        batch_id: str | None = None,
        batch_rank: int | None = None,
    ) -> str:
        """Insert a queued job in a transaction of its own and return its public id.

        ``batch_id`` and ``batch_rank`` are those of :meth:`JobRepository.enqueue` (by default
        the job is a request of its own, ranked at :meth:`JobRepository.next_rank`).
        """
        with self.session_factory() as session, begin_write(session):
            job = JobRepository(session).enqueue(
                kind,
                payload,
                now=self.clock(),
                max_attempts=max_attempts,
                run_after=run_after,
                clip_id=clip_id,
                batch_id=batch_id,
                batch_rank=batch_rank,
            )
            return job.public_id

    def claim(self, worker_id: str, *, kinds: Collection[str] | None = None) -> ClaimedJob | None:
        """Claim the next due job (or one whose lease expired) for ``worker_id``.

        Parameters
        ----------
        worker_id : str
            The claiming worker.
        kinds : collection of str, optional
            Only jobs of these kinds (the worker's lane); every kind when None.

        Returns
        -------
        ClaimedJob or None
            None when nothing is due.
        """
        with self.session_factory() as session, begin_write(session):
            job = JobRepository(session).claim(
                worker_id, now=self.clock(), lease_s=self.lease_s, kinds=kinds
            )
            return None if job is None else ClaimedJob.from_row(job)

    def heartbeat(self, job: ClaimedJob) -> bool:
        """Extend the lease; False when another worker holds the job now."""
        with self.session_factory() as session, session.begin():
            return JobRepository(session).heartbeat(
                job.id, job.worker_id, now=self.clock(), lease_s=self.lease_s
            )

    def progress(self, job: ClaimedJob, fraction: float, message: str | None = None) -> bool:
        """Record progress in 0..1; False when the lease was lost."""
        with self.session_factory() as session, session.begin():
            return JobRepository(session).set_progress(job.id, job.worker_id, fraction, message)

    def complete(self, job: ClaimedJob, apply: Apply | None = None) -> bool:
        """Mark the job done and write its results in the same transaction.

        Parameters
        ----------
        job : ClaimedJob
            The job this worker holds.
        apply : callable, optional
            ``apply(session, now)`` writes the results; it runs only when the fence holds.

        Returns
        -------
        bool
            False when the lease was lost: nothing was written, the result is dropped.
        """
        return self._settle(
            job,
            apply,
            lambda repo, now: repo.complete(job.id, job.worker_id, now=now),
        )

    def retry(self, job: ClaimedJob, error: str, *, delay_s: float | None = None) -> bool:
        """Queue the job again after the backoff of its attempts (or ``delay_s``)."""
        delay = self.backoff(job.attempts) if delay_s is None else float(delay_s)
        return self._settle(
            job,
            None,
            lambda repo, now: repo.retry(job.id, job.worker_id, error, now=now, delay_s=delay),
        )

    def fail(self, job: ClaimedJob, error: str, apply: Apply | None = None) -> bool:
        """End the job ``failed`` with ``error``; ``apply`` records the consequences."""
        return self._settle(
            job,
            apply,
            lambda repo, now: repo.fail(job.id, job.worker_id, error, now=now),
        )

    def release(self, job: ClaimedJob) -> bool:
        """Give the job back to the queue at once (the worker is stopping)."""
        return self._settle(
            job, None, lambda repo, now: repo.release(job.id, job.worker_id, now=now)
        )

    def _settle(
        self,
        job: ClaimedJob,
        apply: Apply | None,
        transition: Callable[[JobRepository, datetime], bool],
    ) -> bool:
        now = self.clock()
        with self.session_factory() as session, begin_write(session):
            if not transition(JobRepository(session), now):
                log.warning(
                    "job %s: lease lost to another worker; result of %s dropped",
                    job.public_id,
                    job.worker_id,
                )
                return False
            if apply is not None:
                apply(session, now)
        return True


def enqueue_ingest(
    session: Session,
    clip: Clip,
    *,
    now: datetime,
    max_attempts: int = 3,
    batch_id: str | None = None,
    batch_rank: int | None = None,
) -> Job:
    """Queue the ingest job of a new clip, in the caller's transaction.

    The payload is ``{"clip_id": clip.id}`` (the internal id) and the job's ``clip_id`` column
    names the clip as well. The clips of one request share ``batch_id`` and take consecutive
    ``batch_rank`` values from :meth:`JobRepository.next_rank`, so that the claim serves
    requests round-robin; left out, the job is a request of its own.
    """
    return JobRepository(session).enqueue(
        "ingest",
        {"clip_id": clip.id},
        now=now,
        max_attempts=max_attempts,
        clip_id=clip.id,
        batch_id=batch_id,
        batch_rank=batch_rank,
    )


def training_shortfall(
    counts: Mapping[str, int], *, min_labeled: int, min_classes: int
) -> str | None:
    """Say why the labeled clips are too few to train on, or return None when they suffice.

    Parameters
    ----------
    counts : mapping of str to int
        Ready labeled clips per label.
    min_labeled, min_classes : int
        ``Settings.train_min_labeled`` and ``Settings.train_min_classes``.

    Returns
    -------
    str or None
        The reason, naming how many clips are needed and how many there are.
    """
    n_labeled = sum(counts.values())
    usable = {lab: n for lab, n in counts.items() if n >= MIN_CLIPS_PER_CLASS}
    n_usable = sum(usable.values())
    need_labeled = max(min_labeled, min_classes * MIN_CLIPS_PER_CLASS)
    if n_usable >= need_labeled and len(usable) >= min_classes:
        return None
    return (
        f"too few labeled clips to train: need at least {need_labeled} labeled ready clips in "
        f"at least {min_classes} labels with {MIN_CLIPS_PER_CLASS} or more clips "
        f"each; there are {n_labeled} labeled ready clips in {len(counts)} labels "
        f"({len(usable)} labels with {MIN_CLIPS_PER_CLASS} or more, holding {n_usable} clips)"
    )


def enqueue_training(
    session: Session,
    *,
    now: datetime,
    descriptor: str,
    params: Mapping[str, Any] | None = None,
    activate: Literal["auto", "always", "never"] = "auto",
    max_attempts: int = 1,
    trigger: str = "admin",
    reason: str | None = None,
) -> tuple[Job, Model]:
    """Create the next model row (``training``) and its train job, in the caller's transaction.

    The payload is ``{"model_version": int, "params": {...}, "activate": rule, "trigger": who}``
    (and ``"reason"`` when given, also the queued job's message); the model row records
    ``descriptor`` (a key, ``"motion@1"``), the descriptor the job trains on, and, until the
    job takes its snapshot, ``snapshot_at = now`` with the live ready clips counted now.

    Parameters
    ----------
    trigger : {"admin", "reindex", "auto"}
        Who queued it: ``POST /v1/admin/retrain``, the end of a reindex, or the worker's
        auto-retrain policy (``GET /v1/jobs`` shows it).
    reason : str, optional
        Why, in words (the policy's ``"auto: 12 labels changed since model 3"``).

    Raises
    ------
    ValueError
        For an unknown ``activate`` rule or ``trigger``.
    sqlalchemy.exc.IntegrityError
        When a training job is already queued or running (the partial unique index): the
        caller rolls back and answers 409.
    """
    if activate not in ACTIVATE_RULES:
        raise ValueError(f"activate={activate!r}: use one of {', '.join(ACTIVATE_RULES)}")
    if trigger not in TRAIN_TRIGGERS:
        raise ValueError(f"trigger={trigger!r}: use one of {', '.join(TRAIN_TRIGGERS)}")
    models = ModelRepository(session)
    version = models.next_version()
    payload: dict[str, Any] = {
        "model_version": version,
        "params": dict(params or {}),
        "activate": activate,
        "trigger": trigger,
    }
    if reason is not None:
        payload["reason"] = reason
    job = JobRepository(session).enqueue("train", payload, now=now, max_attempts=max_attempts)
    job.progress_message = reason
    model = models.create(
        now=now, descriptor=descriptor, params=params, job_id=job.id, version=version
    )
    model.snapshot_at, model.snapshot_clips = now, ClipRepository(session).count_ready()
    return job, model


def enqueue_reindex(
    session: Session, *, now: datetime, descriptor: str, max_attempts: int = 3
) -> Job:
    """Queue a reindex to ``descriptor`` (a key), in the caller's transaction.

    The payload is ``{"descriptor": key}``. Each attempt resumes where the last one stopped (the
    clips still lacking a vector of the descriptor), so a crash costs one batch at most.

    Raises
    ------
    sqlalchemy.exc.IntegrityError
        When a reindex job is already queued or running (a partial unique index).
    """
    return JobRepository(session).enqueue(
        "reindex", {"descriptor": descriptor}, now=now, max_attempts=max_attempts
    )
