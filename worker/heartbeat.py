"""Keep a claimed job's lease alive while its handler runs."""

from __future__ import annotations

import logging
import threading
from types import TracebackType

from service.core.db.queue import ClaimedJob, JobQueue

__all__ = ["Heartbeat"]

log = logging.getLogger(__name__)


class Heartbeat:
    """Extend a job's lease every ``every_s`` seconds from a background thread.

    The lease is extended only while this worker still holds the job (the update is fenced by
    ``worker_id``); the first time it is not, ``lost`` is set and the beat stops. A database
    error is logged and the next beat tries again: the lease is long enough for a few misses.

    Parameters
    ----------
    queue : JobQueue
        The queue the job came from.
    job : ClaimedJob
        The job this worker holds.
    every_s : float
        Seconds between beats (a third of the lease by default in the worker).
    lost : threading.Event, optional
        Set when the lease is lost; a new event when not given.
    """

    def __init__(
        self,
        queue: JobQueue,
        job: ClaimedJob,
        *,
        every_s: float,
        lost: threading.Event | None = None,
    ) -> None:
        if every_s <= 0:
            raise ValueError(f"every_s={every_s} must be positive")
        self.queue, self.job, self.every_s = queue, job, float(every_s)
        self.lost = lost if lost is not None else threading.Event()
        self.beats = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"heartbeat-{job.public_id}", daemon=True
        )

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            try:
                held = self.queue.heartbeat(self.job)
            except Exception:
                log.exception("job %s: heartbeat failed; retrying", self.job.public_id)
                continue
            self.beats += 1
            if not held:
                log.warning("job %s: lease lost to another worker", self.job.public_id)
                self.lost.set()
                return
