"""Use cases of jobs that change them: cancelling a queued or running job.

Reading a job is :func:`service.api.services.training.get_job`.
"""

from __future__ import annotations

import logging

from sqlalchemy.orm import Session

from service.api.errors import Conflict, NotFound
from service.api.schemas import JobOut
from service.api.services.training import job_out
from service.core.db.base import utcnow
from service.core.db.enums import ClipStatus, ModelStatus
from service.core.db.queue import JobRepository, begin_write
from service.core.db.repositories import ClipRepository, ModelRepository

__all__ = ["CANCELLED_BY_ADMIN", "cancel_job"]

log = logging.getLogger(__name__)

#: Error recorded on a cancelled job, and on the clip or model it leaves ``failed``.
CANCELLED_BY_ADMIN = "cancelled by an admin"


def cancel_job(session: Session, job_id: str) -> JobOut:
    """Cancel a queued or running job, and fail what it was making.

    The job ends ``cancelled`` at once, in one transaction with its consequences: the model
    row of a train job ends ``failed`` (it never becomes active) and the clip of an ingest job
    ends ``failed`` (unless it is ``ready`` from an earlier run), both with
    :data:`CANCELLED_BY_ADMIN`. A queued job is then never claimed. The worker running a running
    job notices at its next heartbeat or progress report (its fenced updates need ``running``),
    stops, and writes nothing.

    Parameters
    ----------
    session : Session
        A fresh session; the use case opens and commits its own transaction.
    job_id : str
        Public id (``"j_…"``).

    Returns
    -------
    JobOut
        The job, ``cancelled``.

    Raises
    ------
    NotFound
        When there is no such job.
    Conflict
        When the job has ended already (done, failed or cancelled).
    """
    with begin_write(session):
        jobs = JobRepository(session)
        job = jobs.get_by_public_id(job_id)
        if job is None:
            raise NotFound(f"no job {job_id!r}")
        was = job.status
        now = utcnow()
        cancelled = jobs.cancel(job.id, CANCELLED_BY_ADMIN, now=now)
        if cancelled is None:
            session.refresh(job)
            raise Conflict(
                f"job {job_id} is already {job.status}: only a queued or running job can be "
                "cancelled"
            )
        model = ModelRepository(session).of_job(job.id)
        if model is not None and model.status == ModelStatus.TRAINING:
            ModelRepository(session).mark_failed(model, CANCELLED_BY_ADMIN, now=now)
        clip_pid = None
        if cancelled.clip_id is not None:
            clip = ClipRepository(session).get(cancelled.clip_id, include_deleted=True)
            if clip is not None:
                clip_pid = clip.public_id
                if clip.status != ClipStatus.READY and clip.deleted_at is None:
                    ClipRepository(session).mark_failed(clip, CANCELLED_BY_ADMIN, now=now)
        out = job_out(cancelled, clip_pid, model)
    log.warning("job %s (%s, was %s) cancelled by an admin", job_id, out.kind, was)
    return out
