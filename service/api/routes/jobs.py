"""``/v1/jobs``: the state of background work."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query

from service.api.deps import SessionDep, require_admin
from service.api.schemas import JobItems, JobOut
from service.api.services import job_listing, jobs, training

__all__ = ["router"]

router = APIRouter(prefix="/jobs", tags=["jobs"])


@router.get("", summary="List the newest jobs")
def read_jobs(
    session: SessionDep,
    kind: Annotated[
        str | None, Query(description="Only jobs of this kind (`ingest`, `train`).")
    ] = None,
    status: Annotated[str | None, Query(description="Only jobs in this status.")] = None,
    limit: Annotated[int, Query(ge=1, le=1000, description="At most this many.")] = 20,
) -> JobItems:
    """Return the newest jobs first, each as `GET /v1/jobs/{id}` answers it."""
    return JobItems(items=job_listing.list_jobs(session, kind=kind, status=status, limit=limit))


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


@router.post(
    "/{job_id}/cancel",
    summary="Cancel a job (admin)",
    dependencies=[Depends(require_admin)],
    responses={
        401: {"description": "Missing or wrong admin token."},
        404: {"description": "No such job."},
        409: {"description": "The job has ended already (done, failed or cancelled)."},
    },
)
def cancel_job(job_id: str, session: SessionDep) -> JobOut:
    """Cancel a queued or running job (`Authorization: Bearer <admin token>`).

    The job ends `cancelled` at once. A train job's model ends `failed` and never becomes
    active; an ingest job's clip ends `failed` (unless it was already ready). A running job's
    worker stops at its next heartbeat or progress report and writes nothing.
    """
    return jobs.cancel_job(session, job_id)
