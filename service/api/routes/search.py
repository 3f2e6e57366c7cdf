"""``/v1/search``: k nearest clips by a stored clip or by an uploaded file."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool

from service.api.deps import BlobsDep, IndexDep, SessionFactoryDep, SettingsDep
from service.api.routes._forms import multipart_body, parse_form, read_form
from service.api.schemas import SearchIn, SearchOut, SearchSegmentsOut, SearchUploadForm
from service.api.services import clips, search, segments

__all__ = ["router"]

router = APIRouter(prefix="/search", tags=["search"])


@router.post(
    "",
    summary="Search by a stored clip",
    responses={
        404: {"description": "Unknown clip."},
        409: {"description": "The query clip is not `ready`."},
        422: {"description": "Bad body."},
    },
)
def search_clip(
    body: SearchIn,
    index: IndexDep,
    session_factory: SessionFactoryDep,
    settings: SettingsDep,
    blobs: BlobsDep,
) -> SearchOut | SearchSegmentsOut:
    """Return the `k` nearest ready clips, by increasing distance (ties by id).

    `metric: learned` uses the active model; with none yet, the answer says
    `"metric": "euclidean"` and `model_version` is null. The answer is computed wholly under
    the `model_version` it names. `target: segments` returns time ranges inside the clips
    instead (`SearchSegmentsOut`), optionally for a range `start_s`..`end_s` of the query clip.
    """
    if "k" not in body.model_fields_set:
        body = body.model_copy(update={"k": settings.search_default_k})
    search.check_k(body.k, settings.search_max_k)
    if body.target == "segments":
        return segments.search_segments_by_clip(
            index, session_factory, blobs, body, max_frames=settings.max_frames
        )
    return search.search_by_clip(index, session_factory, body)


@router.post(
    "/upload",
    summary="Search by an uploaded file",
    openapi_extra=multipart_body(SearchUploadForm),
    responses={
        413: {
            "description": "Larger than KINEMETRIC_MAX_UPLOAD_BYTES, more frames than "
            "KINEMETRIC_MAX_FRAMES, or more memory than the server gives one request."
        },
        415: {"description": "Not a recognised motion format."},
        422: {"description": "The file does not parse (the parser's message), or bad fields."},
    },
)
async def search_upload(
    request: Request, index: IndexDep, settings: SettingsDep
) -> SearchOut | SearchSegmentsOut:
    """Parse and embed the uploaded motion on the fly (it is not stored), then search.

    Same answer as `POST /v1/search`, with `"query": {"name": …}`.
    """
    form = parse_form(SearchUploadForm, await read_form(request))
    k = form.k if "k" in form.model_fields_set else settings.search_default_k
    search.check_k(k, settings.search_max_k)

    def run() -> SearchOut | SearchSegmentsOut:
        upload = clips.prepare_upload(form.file, form.skeleton, label=None, name=form.name)
        if form.target == "segments":
            return segments.search_segments_by_upload(
                index,
                upload,
                k=k,
                metric=form.metric,
                label=form.label,
                max_frames=settings.max_frames,
            )
        return search.search_by_upload(
            index,
            upload,
            k=k,
            metric=form.metric,
            label=form.label,
            max_frames=settings.max_frames,
        )

    return await run_in_threadpool(run)
