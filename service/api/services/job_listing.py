"""Use case behind ``GET /v1/jobs``: the most recent jobs, newest first.

Kept apart from :mod:`service.api.services.training` (which reads one job) so that the listing
only adds a module; it reuses :func:`service.api.services.training.job_out` for the view.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from service.api.errors import UnprocessableEntity
from service.api.schemas import JobOut
from service.api.services.training import job_out
from service.core.db.enums import JOB_KINDS, JOB_STATUSES, JobKind
from service.core.db.queue import JobRepository
from service.core.db.repositories import ClipRepository, ModelRepository

__all__ = ["list_jobs"]


def list_jobs(
    session: Session, *, kind: str | None = None, status: str | None = None, limit: int = 20
) -> list[JobOut]:
    """Return the newest jobs, optionally of one kind and status.

    Parameters
    ----------
    session : Session
        A fresh session; the use case opens its own transaction.
    kind : str, optional
        Only jobs of this kind (one of ``JOB_KINDS``).
    status : str, optional
        Only jobs in this status (one of ``JOB_STATUSES``).
    limit : int
        At most this many jobs (the route bounds it to 1..1000).

    Returns
    -------
    list of JobOut
        Newest first (by creation, then id).

    Raises
    ------
    UnprocessableEntity
        When ``kind`` or ``status`` is not one the service knows.
    """
    if kind is not None and kind not in JOB_KINDS:
        raise UnprocessableEntity(f"kind: must be one of {', '.join(JOB_KINDS)}, got {kind!r}")
    if status is not None and status not in JOB_STATUSES:
        raise UnprocessableEntity(
            f"status: must be one of {', '.join(JOB_STATUSES)}, got {status!r}"
        )
    with session.begin():
        rows = JobRepository(session).recent(limit=limit, kind=kind, status=status)
        clip_ids = {j.clip_id for j in rows if j.clip_id is not None}
        clips = ClipRepository(session).public_ids_of(clip_ids)
        models = ModelRepository(session).of_jobs([j.id for j in rows if j.kind == JobKind.TRAIN])
        return [
            job_out(j, None if j.clip_id is None else clips.get(j.clip_id), models.get(j.id))
            for j in rows
        ]
