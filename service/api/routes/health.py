"""Liveness, readiness and Prometheus metrics (outside ``/v1``: no API key needed)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _package_version

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response

from service.api.metrics import CONTENT_TYPE_LATEST
from service.api.schemas import HealthOut, ReadyOut
from service.api.services.ops import check_ready
from service.api.state import state_of

__all__ = ["router"]

router = APIRouter(tags=["operations"])

try:
    SERVICE_VERSION: str | None = _package_version("kinemetric")
except PackageNotFoundError:  # running from a tree that was never installed
    SERVICE_VERSION = None


@router.get("/healthz", summary="Liveness: the process runs")
def healthz() -> HealthOut:
    """Answer 200 `{"status": "ok", "version": "…"}` while the process runs; checks nothing else."""
    return HealthOut(version=SERVICE_VERSION)


@router.get(
    "/readyz",
    summary="Readiness: the database answers and its schema is current",
    responses={503: {"description": "Not ready; `detail` says why."}},
)
async def readyz(request: Request) -> ReadyOut:
    """Answer 200 when the database answers and its schema is at the newest migration.

    Otherwise 503 with the reason (database unreachable, schema not created or behind).
    """
    ready, reason, revision = await run_in_threadpool(check_ready, state_of(request).engine)
    if not ready:
        return JSONResponse(status_code=503, content={"detail": reason})  # type: ignore[return-value]
    return ReadyOut(schema_revision=revision)


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Text format 0.0.4"}},
)
async def metrics(request: Request) -> Response:
    """Return the metrics in the Prometheus text format.

    Requests by route and status, latency histograms per route, jobs by kind and status, clips
    by status, the active model version and this replica's index size.
    """
    body = await run_in_threadpool(state_of(request).metrics.render)
    return Response(content=body, media_type=CONTENT_TYPE_LATEST)
