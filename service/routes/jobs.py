"""``/v1/jobs``: the state of background work."""

from __future__ import annotations

from fastapi import APIRouter

from service.deps import SessionDep
from service.schemas import JobOut
from service.services import training

__all__ = ["router"]

router = APIRouter(prefix="/jobs", tags=["jobs"])


@router.get(
    "/{job_id}",
    summary="Get a job",
    responses={404: {"description": "No such job."}},
)
def read_job(job_id: str, session: SessionDep) -> JobOut:
    """Return an ingest or train job: status, attempts, last error, timestamps and progress.

    A train job also names the `model_version` it writes; an ingest job the `clip_id` it reads.
    """
    return training.get_job(session, job_id)
