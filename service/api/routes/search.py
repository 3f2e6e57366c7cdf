"""``/v1/search``: k nearest clips by a stored clip or by an uploaded file."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool

from service.api.deps import BlobsDep, IndexDep, SessionFactoryDep, SettingsDep
from service.api.errors import UnprocessableEntity
from service.api.routes._forms import multipart_body, parse_form, read_form
from service.api.schemas import (
    SearchBatchIn,
    SearchBatchOut,
    SearchIn,
    SearchOut,
    SearchSegmentsOut,
    SearchUploadForm,
)
from service.api.services import clips, search, segments

__all__ = ["router"]

router = APIRouter(prefix="/search", tags=["search"])


@router.post(
    "",
    summary="Search by a stored clip",
    responses={
        404: {"description": "Unknown clip (`clip_id`, `clip_name` or an example, named)."},
        409: {
            "description": "The query clip (or an example, named) is not `ready`, or the "
            "`cursor` was made under another model."
        },
        413: {
            "description": "A `target: segments` range whose features ran out of the memory "
            "the server gives one request."
        },
        422: {
            "description": "Bad body: a bad field, a `clip_name` several clips have (listed), a "
            "filter naming an unknown label (the message names the closest ones), `offset + k` "
            "past 10,000, a cursor of another query."
        },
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

    The query is a clip (`clip_id`, or `clip_name` when one live clip has it) or examples:
    `positive` (and `negative`) clips combined in the metric's space (API.md, "More like these").

    `metric: learned` uses the active model; with none yet, the answer says
    `"metric": "euclidean"` and `model_version` is null. The answer is computed wholly under
    the `model_version` it names. `filter` keeps only the clips meeting it (the exact k best
    among them); `offset` or `cursor` pages through the same ranking. `target: segments`
    returns time ranges inside the clips instead (`SearchSegmentsOut`), optionally for a range
    `start_s`..`end_s` of the query clip.
    With `explain: true` each hit lists the `explain_top` (3) feature groups of largest exact
    share of its squared distance.
    """
    body = _with_default_k(body, settings.search_default_k)
    search.check_k(body.k, settings.search_max_k)
    if body.target == "segments":
        return segments.search_segments_by_clip(
            index, session_factory, blobs, body, max_frames=settings.max_frames
        )
    return search.search_by_clip(index, session_factory, body)


def _with_default_k(body: SearchIn, default_k: int) -> SearchIn:
    if "k" not in body.model_fields_set:
        return body.model_copy(update={"k": default_k})
    return body


@router.post(
    "/batch",
    summary="Search by several stored clips at once",
    responses={
        404: {"description": "A query's clip is unknown (the message names its position)."},
        409: {"description": "A query's clip is not `ready`, or its cursor is of another model."},
        422: {
            "description": "Bad body, more than 100 queries, or a bad query (named by position)."
        },
    },
)
def search_batch(
    body: SearchBatchIn, index: IndexDep, session_factory: SessionFactoryDep, settings: SettingsDep
) -> SearchBatchOut:
    """Answer up to 100 searches by stored clips together, under one model version.

    Each query is the body of `POST /v1/search` (its own `k`, `metric`, `filter`, `offset`...)
    and its answer is exactly what that endpoint would answer; queries sharing a metric and a
    filter are ranked in one pass over the index. One bad query fails the whole batch with the
    status it would get alone, its message starting with its position (`queries[3]: …`).
    """
    queries = []
    for pos, query in enumerate(body.queries):
        if query.target == "segments":  # a batch answers clips: one segment search per request
            raise UnprocessableEntity(
                f"queries[{pos}]: target 'segments' is not batched; send it to POST /v1/search"
            )
        query = _with_default_k(query, settings.search_default_k)
        try:
            search.check_k(query.k, settings.search_max_k)
        except UnprocessableEntity as exc:
            raise UnprocessableEntity(f"queries[{pos}]: {exc.detail}") from None
        queries.append(query)
    return search.search_batch(index, session_factory, SearchBatchIn(queries=queries))


@router.post(
    "/upload",
    summary="Search by an uploaded file",
    openapi_extra=multipart_body(SearchUploadForm),
    responses={
        409: {"description": "The `cursor` was made under another model."},
        413: {
            "description": "Larger than KINEMETRIC_MAX_UPLOAD_BYTES, more frames than "
            "KINEMETRIC_MAX_FRAMES, or more memory than the server gives one request."
        },
        415: {"description": "Not a recognised motion format."},
        422: {
            "description": "The file does not parse (the parser's message), or bad fields "
            "(a bad `filter`, an unknown label in it, a page past the window)."
        },
    },
)
async def search_upload(
    request: Request,
    index: IndexDep,
    settings: SettingsDep,
    session_factory: SessionFactoryDep,
    blobs: BlobsDep,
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
            unsupported = [f for f in ("filter", "cursor") if getattr(form, f) is not None]
            unsupported += [f for f in ("offset", "explain") if getattr(form, f)]
            if unsupported:
                raise UnprocessableEntity(
                    "target 'segments' takes k, metric, label, name, refine and "
                    "refine_candidates, not " + ", ".join(unsupported)
                )
            return segments.search_segments_by_upload(
                index,
                upload,
                k=k,
                metric=form.metric,
                label=form.label,
                max_frames=settings.max_frames,
                refine=form.refine,
                refine_candidates=form.refine_candidates,
                session_factory=session_factory,
                blobs=blobs,
            )
        return search.search_by_upload(
            index,
            upload,
            k=k,
            metric=form.metric,
            label=form.label,
            max_frames=settings.max_frames,
            flt=form.search_filter(),
            offset=form.offset,
            cursor=form.cursor,
            explain_top=form.explain_top if form.explain else None,
        )

    return await run_in_threadpool(run)
