"""The job loop: claim, run under a heartbeat, then complete, retry or fail (STYLE.md sec. 7)."""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Collection, Mapping
from datetime import datetime, timedelta

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from service.db.base import utcnow
from service.db.engine import make_engine, make_session_factory
from service.db.queue import Apply, ClaimedJob, Clock, JobQueue
from service.db.repositories import JobRepository
from service.settings import Settings
from worker.heartbeat import Heartbeat
from worker.jobs import (
    FatalJobError,
    Handler,
    JobContext,
    JobInterrupted,
    LeaseLost,
    RetryLater,
    default_handlers,
)
from worker.retrain_policy import PolicyDecision, check_retrain_policy

__all__ = ["Worker", "default_worker_id"]

log = logging.getLogger(__name__)

_MAX_ERROR_CHARS = 4000
#: Longest wait of the worker thread between two looks at its running job (seconds).
_WATCH_S = 0.25
#: Longest time a handler gets to stop by itself once its job was settled without it.
_GRACE_MAX_S = 5.0


def default_worker_id() -> str:
    """Return an id naming this process: ``host:pid:random``."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def _describe(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    if not isinstance(exc, FatalJobError | RetryLater):
        text = f"{type(exc).__name__}: {text}"
    return text[:_MAX_ERROR_CHARS]


class Worker:
    """Runs jobs from the database queue until told to stop.

    Parameters
    ----------
    settings : Settings
        Database URL, data folder and the worker knobs (``worker_poll_s``, ``worker_lease_s``,
        ``job_backoff_s``…).
    session_factory : sessionmaker, optional
        Sessions on the service database; by default the worker builds its own engine from
        ``settings.database_url`` and disposes of it when :meth:`run` returns.
    worker_id : str, optional
        The id written into claimed jobs; :func:`default_worker_id` by default.
    handlers : mapping, optional
        Handler per job kind; :func:`worker.jobs.default_handlers` by default.
    clock : callable, optional
        Current time (aware); tests freeze it.
    kinds : collection of str, optional
        The job kinds this worker claims (its lane); every kind when None. The embedded worker
        runs one lane for ``train`` and one for every other kind, so a long training never holds
        up ingestion.

    Notes
    -----
    With ``auto_retrain`` on, a worker whose lane claims ``train`` jobs looks at the
    auto-retrain policy (:mod:`worker.retrain_policy`) when it finds the queue empty, at most
    every ``auto_retrain_check_s`` seconds of its clock; a failing look is logged and the loop
    goes on.

    Each job's handler runs in a thread of its own while the worker's thread watches it: when
    the job has run longer than its kind's timeout (``Settings.timeout_s``), or when it was
    cancelled or taken over (the heartbeat's fenced update fails), the worker settles it (a
    timeout ends ``failed`` with a message naming the setting), gives the handler a short grace
    to stop at its next check, and moves on. A handler that hangs without ever checking is left
    behind in its (daemon) thread; whatever it returns later is never written.
    """

    def __init__(
        self,
        settings: Settings,
        session_factory: sessionmaker[Session] | None = None,
        worker_id: str | None = None,
        *,
        handlers: Mapping[str, Handler] | None = None,
        clock: Clock = utcnow,
        kinds: Collection[str] | None = None,
    ) -> None:
        self.settings = settings
        self._engine: Engine | None = None
        if session_factory is None:
            self._engine = make_engine(settings.database_url)
            session_factory = make_session_factory(self._engine)
        self.session_factory = session_factory
        self.worker_id = worker_id or default_worker_id()
        self.clock = clock
        self.queue = JobQueue(
            session_factory,
            clock=clock,
            lease_s=settings.worker_lease_s,
            backoff=settings.backoff_s,
        )
        self._handlers = dict(handlers) if handlers is not None else None
        self.kinds = tuple(kinds) if kinds is not None else None
        self.stop_event = threading.Event()
        #: Handler threads left running after their job was settled without them.
        self.abandoned: list[threading.Thread] = []
        self._next_policy_look: datetime | None = None
        #: What the last look at the auto-retrain policy found (None before the first).
        self.last_policy_decision: PolicyDecision | None = None

    @property
    def handlers(self) -> dict[str, Handler]:
        """The handler per job kind (the product's handlers are imported on first use)."""
        if self._handlers is None:
            self._handlers = default_handlers()
        return self._handlers

    def run(self, stop: threading.Event | None = None) -> None:
        """Process jobs until ``stop`` is set.

        When the queue is empty the worker waits ``worker_poll_s`` on the event, so setting it
        ends the wait at once. A job in progress when ``stop`` is set either finishes, or, when
        its handler checks for interruption (training does, between steps), goes back to the
        queue unfinished and without counting the attempt.

        Parameters
        ----------
        stop : threading.Event, optional
            Set it to stop the loop; :attr:`stop_event` by default.
        """
        stop = stop if stop is not None else self.stop_event
        log.info("worker %s started", self.worker_id)
        try:
            while not stop.is_set():
                try:
                    worked = self.run_once(stop)
                except Exception:  # a database outage must not end the loop
                    log.exception("worker %s: turn failed; waiting", self.worker_id)
                    worked = False
                if not worked:
                    self._look_at_policy()
                    stop.wait(self.settings.worker_poll_s)
        finally:
            log.info("worker %s stopped", self.worker_id)
            self.close()

    def close(self) -> None:
        """Dispose of the engine this worker built (if any)."""
        if self._engine is not None:
            self._engine.dispose()
            self._engine = None

    @property
    def applies_retrain_policy(self) -> bool:
        """Whether this worker looks at the auto-retrain policy: it is on, and we claim training."""
        return self.settings.auto_retrain and (self.kinds is None or "train" in self.kinds)

    def check_retrain_policy(self) -> PolicyDecision | None:
        """Look at the auto-retrain policy when a look is due; None when it is not.

        A look is due when :attr:`applies_retrain_policy` holds and ``auto_retrain_check_s``
        seconds of :attr:`clock` have passed since the last one (the first look is due at
        once). A look that raises still counts, so a database outage is not hammered.

        Returns
        -------
        PolicyDecision or None
            What the look found (``outcome="queued"`` with the job when it queued a training).
        """
        if not self.applies_retrain_policy:
            return None
        now = self.clock()
        if self._next_policy_look is not None and now < self._next_policy_look:
            return None
        self._next_policy_look = now + timedelta(seconds=self.settings.auto_retrain_check_s)
        decision = check_retrain_policy(self.session_factory, self.settings, now=now)
        last = self.last_policy_decision
        changed = last is None or decision.outcome != last.outcome
        self.last_policy_decision = decision
        if decision.outcome == "queued":
            log.info(
                "auto-retrain: train job %s queued for model %s: %s",
                decision.job_id,
                decision.model_version,
                decision.reason,
            )
        else:  # the same answer every minute is noise; a new one is news
            log.log(
                logging.INFO if changed else logging.DEBUG,
                "auto-retrain: nothing queued (%s): %s",
                decision.outcome,
                decision.reason,
            )
        return decision

    def _look_at_policy(self) -> None:
        try:
            self.check_retrain_policy()
        except Exception:  # the policy is an extra: it never ends the loop
            log.exception(
                "worker %s: auto-retrain look failed; next in %g s",
                self.worker_id,
                self.settings.auto_retrain_check_s,
            )

    def run_once(self, stop: threading.Event | None = None) -> bool:
        """Claim one job and run it to its end.

        Parameters
        ----------
        stop : threading.Event, optional
            Passed to the handler's context; :attr:`stop_event` by default.

        Returns
        -------
        bool
            True when a job was claimed, False when nothing was due.
        """
        job = self.queue.claim(self.worker_id, kinds=self.kinds)
        if job is None:
            return False
        log.info("job %s (%s) claimed, attempt %d", job.public_id, job.kind, job.attempts)
        self._process(job, stop if stop is not None else self.stop_event)
        return True

    def _process(self, job: ClaimedJob, stop: threading.Event) -> None:
        handler = self.handlers.get(job.kind)
        if handler is None:
            self.queue.fail(job, f"no handler for job kind {job.kind!r}")
            return
        if job.attempts > job.max_attempts:
            # Reclaimed after its lease expired with every attempt used: the workers that ran it
            # died (killed, out of memory) before settling it. Running it again would loop.
            self._fail(
                handler,
                job,
                f"gave up after {job.max_attempts} attempt(s): the lease expired each time "
                "(the worker running it stopped without finishing)",
            )
            return
        ctx = JobContext(
            job=job,
            settings=self.settings,
            session_factory=self.session_factory,
            queue=self.queue,
            clock=self.clock,
            stop=stop,
        )
        every_s = self.settings.worker_lease_s / 3
        with Heartbeat(self.queue, job, every_s=every_s, lost=ctx.lease_lost):
            run = _HandlerRun(handler, ctx)
            if not self._watch(handler, job, ctx, run):
                return
            try:
                apply = run.outcome()
                if ctx.lease_lost.is_set():
                    raise LeaseLost(f"job {job.public_id}: lease lost")
                if self.queue.complete(job, apply):
                    log.info("job %s done", job.public_id)
            except LeaseLost:
                self._log_lost(job)
            except JobInterrupted:
                if self.queue.release(job):
                    log.info("job %s released: the worker is stopping", job.public_id)
            except FatalJobError as exc:
                self._fail(handler, job, _describe(exc))
            except MemoryError:
                # The same input asks for the same memory again: retrying only blocks the worker
                # (three attempts of a memory bomb held it for two minutes).
                log.exception("job %s ran out of memory; not retried", job.public_id)
                self._fail(
                    handler,
                    job,
                    "ran out of memory: the job needs more memory than this worker has; it is "
                    "not retried",
                )
            except Exception as exc:
                error = _describe(exc)
                if job.attempts < job.max_attempts:
                    log.exception(
                        "job %s: attempt %d/%d failed; retrying",
                        job.public_id,
                        job.attempts,
                        job.max_attempts,
                    )
                    delay = exc.delay_s if isinstance(exc, RetryLater) else None
                    self.queue.retry(job, error, delay_s=delay)
                else:
                    log.exception(
                        "job %s: attempt %d/%d failed; giving up",
                        job.public_id,
                        job.attempts,
                        job.max_attempts,
                    )
                    self._fail(handler, job, error)

    def _watch(self, handler: Handler, job: ClaimedJob, ctx: JobContext, run: _HandlerRun) -> bool:
        """Run the handler and wait for it; False when the job was settled without it.

        The handler has ``Settings.timeout_s(job.kind)`` seconds. Past that, the job ends
        ``failed`` with a message naming the setting. When the lease is lost meanwhile (the job
        was cancelled or taken over), the worker stops waiting as well. Either way the handler
        gets a short grace to stop at its next check, then is left behind.
        """
        limit_s, variable = self.settings.timeout_s(job.kind)
        deadline = time.monotonic() + limit_s
        run.start()
        while not run.done.wait(min(max(deadline - time.monotonic(), 0.0), _WATCH_S)):
            if ctx.lease_lost.is_set():
                self._log_lost(job)
                break
            if time.monotonic() >= deadline:
                ctx.lease_lost.set()  # the job is no longer this handler's: its checks raise
                self._fail(
                    handler,
                    job,
                    f"timed out: still running after {limit_s:g} s, the limit for {job.kind} "
                    f"jobs ({variable}={limit_s:g})",
                )
                break
        else:
            return True
        grace_s = min(_GRACE_MAX_S, self.settings.worker_lease_s / 3)
        if not run.done.wait(grace_s):
            log.warning(
                "job %s: the handler did not stop within %.1f s; left behind (its result "
                "will not be written)",
                job.public_id,
                grace_s,
            )
            self.abandoned = [t for t in self.abandoned if t.is_alive()] + [run.thread]
        return False

    def _log_lost(self, job: ClaimedJob) -> None:
        try:
            with self.session_factory() as session:
                row = JobRepository(session).get(job.id)
                status = None if row is None else row.status
        except Exception:  # only for the log line
            status = None
        if status == "cancelled":
            log.warning("job %s was cancelled; its work is dropped", job.public_id)
        else:
            log.warning("job %s: lease lost; its work is dropped", job.public_id)

    def _fail(self, handler: Handler, job: ClaimedJob, error: str) -> None:
        def apply(session: Session, now: datetime) -> None:
            handler.on_failed(session, job, error, now)

        try:
            ended = self.queue.fail(job, error, apply=apply)
        except Exception:
            log.exception(
                "job %s: recording the failure failed; failing the job alone", job.public_id
            )
            ended = self.queue.fail(job, error)
        if ended:
            log.warning("job %s failed: %s", job.public_id, error)


class _HandlerRun:
    """One call of ``handler.run(ctx)`` in a daemon thread, keeping its result or exception."""

    def __init__(self, handler: Handler, ctx: JobContext) -> None:
        self.handler, self.ctx = handler, ctx
        self.done = threading.Event()
        self._result: Apply | None = None
        self._error: BaseException | None = None
        self.thread = threading.Thread(
            target=self._run, name=f"job-{ctx.job.public_id}", daemon=True
        )

    def start(self) -> None:
        """Start the handler."""
        self.thread.start()

    def _run(self) -> None:
        try:
            self._result = self.handler.run(self.ctx)
        except BaseException as exc:  # handed to the worker's thread by outcome()
            self._error = exc
        finally:
            self.done.set()

    def outcome(self) -> Apply | None:
        """Return what the handler returned, or raise what it raised."""
        if self._error is not None:
            raise self._error
        return self._result
