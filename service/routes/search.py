"""``/v1/search``: k nearest clips by a stored clip or by an uploaded file."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool

from service.deps import IndexDep, SessionFactoryDep, SettingsDep
from service.routes._forms import multipart_body, read_form
from service.schemas import MAX_K, SearchIn, SearchOut
from service.services import clips, search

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
    body: SearchIn, index: IndexDep, session_factory: SessionFactoryDep, settings: SettingsDep
) -> SearchOut:
    """Return the `k` nearest ready clips, by increasing distance (ties by id).

    `metric: learned` uses the active model; with none yet, the answer says
    `"metric": "euclidean"` and `model_version` is null. The answer is computed wholly under
    the `model_version` it names.
    """
    if "k" not in body.model_fields_set:
        body = body.model_copy(update={"k": settings.search_default_k})
    search.check_k(body.k, settings.search_max_k)
    return search.search_by_clip(index, session_factory, body)


_SEARCH_UPLOAD_BODY = multipart_body(
    {
        "file": {"type": "string", "format": "binary", "description": "The query motion."},
        "skeleton": {"type": "string", "format": "binary", "description": "ASF of an AMC."},
        "k": {"type": "integer", "minimum": 1, "maximum": MAX_K, "default": 10},
        "metric": {"type": "string", "enum": ["learned", "euclidean"], "default": "learned"},
        "label": {"type": "string", "description": "Only return clips with this label."},
        "name": {"type": "string", "description": "Name echoed in `query` (default: file name)."},
    },
    ["file"],
)


@router.post(
    "/upload",
    summary="Search by an uploaded file",
    openapi_extra=_SEARCH_UPLOAD_BODY,
    responses={
        413: {
            "description": "Larger than KINEMETRIC_MAX_UPLOAD_BYTES, more frames than "
            "KINEMETRIC_MAX_FRAMES, or more memory than the server gives one request."
        },
        415: {"description": "Not a recognised motion format."},
        422: {"description": "The file does not parse (the parser's message), or bad fields."},
    },
)
async def search_upload(request: Request, index: IndexDep, settings: SettingsDep) -> SearchOut:
    """Parse and embed the uploaded motion on the fly (it is not stored), then search.

    Same answer as `POST /v1/search`, with `"query": {"name": …}`.
    """
    form = await read_form(request)
    form.reject_unknown(("file", "skeleton", "k", "metric", "label", "name"))
    k, metric, label = search.parse_search_form(
        form.text("k"),
        form.text("metric"),
        form.text("label"),
        default_k=settings.search_default_k,
        max_k=settings.search_max_k,
    )
    file, skeleton, name = (
        form.file("file", required=True),
        form.file("skeleton"),
        form.text("name"),
    )

    def run() -> SearchOut:
        upload = clips.prepare_upload(file, skeleton, label=None, name=name)
        return search.search_by_upload(
            index, upload, k=k, metric=metric, label=label, max_frames=settings.max_frames
        )

    return await run_in_threadpool(run)
