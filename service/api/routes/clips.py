"""``/v1/clips``: upload, list, read, relabel, delete and download motion clips."""

from __future__ import annotations

from datetime import datetime
from functools import partial
from typing import Annotated, Any, Literal
from urllib.parse import quote

from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError

from service.api.deps import BlobsDep, SessionDep
from service.api.errors import UnprocessableEntity
from service.api.inputs import AsciiFloat, AsciiInt
from service.api.routes._forms import multipart_body, parse_form, read_form
from service.api.schemas import (
    MAX_LABEL_BATCH,
    ClipItems,
    ClipLabelBatch,
    ClipLabelResult,
    ClipOut,
    ClipPatch,
    ClipUploadForm,
    Page,
    PrintableText,
    SearchFilter,
    ToLabelOut,
    filter_problems,
)
from service.api.services import clips, labeling
from service.api.state import state_of
from service.core.suggestions import MAX_QUEUE

__all__ = ["router"]

router = APIRouter(prefix="/clips", tags=["clips"])

_NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"description": "No such clip."}}


def _clip_response(clip: ClipOut, created: bool) -> JSONResponse:
    headers = {"Location": f"/v1/clips/{clip.id}"}
    return JSONResponse(
        status_code=202 if created else 200, content=clip.model_dump(mode="json"), headers=headers
    )


@router.post(
    "",
    summary="Upload a clip",
    status_code=202,
    response_model=ClipOut,
    openapi_extra=multipart_body(ClipUploadForm),
    responses={
        200: {"model": ClipOut, "description": "The same bytes were stored before (`duplicate`)."},
        202: {
            "model": ClipOut | ClipItems,
            "description": "Stored and queued for ingestion (`{items}` for a zip).",
        },
        409: {
            "description": "An AMC sent with another skeleton than the queued or processing "
            "clip that holds it (the message names the clip)."
        },
        413: {
            "description": "Larger than KINEMETRIC_MAX_UPLOAD_BYTES, or a zip over "
            "KINEMETRIC_MAX_ZIP_INFLATED_BYTES, KINEMETRIC_MAX_ZIP_RATIO or "
            "KINEMETRIC_MAX_CLIPS_PER_UPLOAD."
        },
        415: {"description": "Not a recognised motion format (decided by content)."},
        422: {"description": "Form fields wrong (missing file, AMC without skeleton, …)."},
    },
)
async def upload_clip(request: Request) -> Response:
    """Store a motion file and queue its ingestion; poll `GET /v1/clips/{id}` until `ready`.

    The format is decided by content. An AMC needs its ASF: send it as a second file part
    `skeleton`, or upload a zip of one .asf and its .amc files (each AMC becomes a clip; the
    answer is then `{"items": [...]}`). Uploading bytes that are already stored answers 200 with
    that clip and `"duplicate": true`.
    """
    form = parse_form(ClipUploadForm, await read_form(request))
    state = state_of(request)
    settings = state.settings
    limits = clips.zip_limits(settings)
    uploads, from_zip = await run_in_threadpool(  # sniffing and unzipping are CPU work
        partial(
            clips.prepare_uploads,
            form.file,
            form.skeleton,
            label=form.label,
            name=form.name,
            zip_limits=limits,
        )
    )

    def store() -> list[tuple[ClipOut, bool]]:  # all the clips of a zip, or none
        with state.session_factory() as session:
            return clips.store_uploads(session, state.blobs, settings, uploads)

    stored = await run_in_threadpool(store)
    if not from_zip:
        return _clip_response(*stored[0])
    created = any(flag for _, flag in stored)
    body = ClipItems(items=[clip for clip, _ in stored]).model_dump(mode="json")
    return JSONResponse(status_code=202 if created else 200, content=body)


@router.get("", summary="List clips")
def read_clips(
    request: Request,
    session: SessionDep,
    label: Annotated[str | None, Query(description="Only clips with this label.")] = None,
    status: Annotated[
        Literal["queued", "processing", "ready", "failed"] | None,
        Query(description="Only clips in this status."),
    ] = None,
    limit: Annotated[AsciiInt, Query(ge=1, le=1000, description="Page size.")] = 100,
    cursor: Annotated[str | None, Query(description="`next_cursor` of the previous page.")] = None,
    sha256: Annotated[
        str | None,
        Query(description="Only the clip holding these bytes (hex digest); for resumable imports."),
    ] = None,
    labels: Annotated[
        list[str] | None,
        Query(description="Label is one of these (repeat the parameter: `labels=a&labels=b`)."),
    ] = None,
    unlabeled: Annotated[
        bool | None, Query(description="`true`: only clips without a label; `false`: labeled.")
    ] = None,
    formats: Annotated[
        list[str] | None, Query(description="Format is one of these (repeat the parameter).")
    ] = None,
    source_joints: Annotated[
        list[AsciiInt] | None,
        Query(description="The clip's skeleton has one of these numbers of joints (repeat)."),
    ] = None,
    min_duration_s: Annotated[AsciiFloat | None, Query(description="Duration ≥ (s).")] = None,
    max_duration_s: Annotated[AsciiFloat | None, Query(description="Duration ≤ (s).")] = None,
    min_fps: Annotated[AsciiFloat | None, Query(description="Frame rate ≥ (fps).")] = None,
    max_fps: Annotated[AsciiFloat | None, Query(description="Frame rate ≤ (fps).")] = None,
    name_contains: Annotated[
        str | None, Query(description="Name contains this text, ignoring case.")
    ] = None,
    created_after: Annotated[
        datetime | None, Query(description="Uploaded strictly after (no zone: UTC).")
    ] = None,
    created_before: Annotated[
        datetime | None, Query(description="Uploaded strictly before (no zone: UTC).")
    ] = None,
    suggested_label: Annotated[
        PrintableText | None,
        Query(description="Only unlabeled ready clips with this suggested label."),
    ] = None,
    min_confidence: Annotated[
        float | None,
        Query(ge=0.0, le=1.0, description="Only clips whose suggestion is at least this sure."),
    ] = None,
) -> Page[ClipOut]:
    """Return clips in upload order, one page at a time; follow `next_cursor` until null.

    The filter parameters are those of search's `filter` object (all must hold); they are
    applied in the query, so every page is full until the last.

    Each unlabeled ready clip carries its suggested label and confidence; `suggested_label` and
    `min_confidence` keep only the clips whose suggestion passes them.
    """
    given = {
        name: value
        for name, value in (
            ("labels", labels),
            ("unlabeled", unlabeled),
            ("formats", formats),
            ("source_joints", source_joints),
            ("min_duration_s", min_duration_s),
            ("max_duration_s", max_duration_s),
            ("min_fps", min_fps),
            ("max_fps", max_fps),
            ("name_contains", name_contains),
            ("created_after", created_after),
            ("created_before", created_before),
        )
        if value is not None
    }
    try:
        where = SearchFilter.model_validate(given) if given else None
    except ValidationError as exc:
        raise UnprocessableEntity(filter_problems(exc)) from None
    items, next_cursor = clips.list_clips(
        session,
        limit=limit,
        cursor=cursor,
        label=label,
        status=status,
        sha256=sha256,
        where=where,
        hints=lambda: labeling.current_suggestions(request),
        suggested_label=suggested_label,
        min_confidence=min_confidence,
    )
    return Page[ClipOut](items=items, next_cursor=next_cursor)


@router.get("/to-label", summary="Clips to label next")
def read_to_label(
    request: Request,
    session: SessionDep,
    n: Annotated[AsciiInt, Query(ge=1, le=MAX_QUEUE, description="How many clips (1-200).")] = 20,
) -> ToLabelOut:
    """Return unlabeled ready clips, the ones whose label would help most first.

    The order weighs how unsure the suggestion is, how many unlabeled clips lie close by, and how
    few labels the suggested class has, and spreads one page over the library (METHOD.md
    sec 12). Each clip carries its suggestion, to accept or correct with `POST /v1/clips/labels`.
    """
    return labeling.to_label(session, labeling.current_suggestions(request), n)


@router.post(
    "/labels",
    summary="Label many clips",
    responses={
        404: {"description": "An id names no live clip (the message names it); nothing changed."},
        422: {
            "description": f"No items, more than {MAX_LABEL_BATCH}, an id twice, or a label "
            "empty, too long or with a control character."
        },
    },
)
def label_clips(request: Request, batch: ClipLabelBatch, session: SessionDep) -> ClipLabelResult:
    """Set the labels of up to 1000 clips at once: all of them, or none on any error.

    An item whose label is the clip's current suggestion is recorded as `accepted_suggestion`,
    any other as `human`, with `labeled_by` (the `X-Kinemetric-User` header) and `labeled_at`.
    Search and the next training see the labels at once, as with `PATCH`.
    """
    who = labeling.labeled_by(request)
    labeling.check_ids(batch)  # a malformed id is a 404 before anything is read
    return labeling.label_clips(
        session, batch, suggestions=labeling.current_suggestions(request), who=who
    )


@router.get("/{clip_id}", summary="Get a clip", responses=_NOT_FOUND)
def read_clip(request: Request, clip_id: str, session: SessionDep) -> ClipOut:
    """Return one clip: status, error (when failed), frames, fps, skeleton mapping, suggestion."""
    return clips.get_clip(session, clip_id, lambda: labeling.current_suggestions(request))


@router.patch("/{clip_id}", summary="Relabel or rename a clip", responses=_NOT_FOUND)
def update_clip(request: Request, clip_id: str, patch: ClipPatch, session: SessionDep) -> ClipOut:
    """Change `label` (null removes it) and/or `name`.

    Labels feed the next training; search results and the `label` filter see the change at once.
    A label change is recorded as `human`, with `labeled_by` (the `X-Kinemetric-User` header)
    and `labeled_at`.
    """
    return clips.patch_clip(session, clip_id, patch, labeled_by=labeling.labeled_by(request))


@router.delete("/{clip_id}", status_code=204, summary="Delete a clip", responses=_NOT_FOUND)
def remove_clip(clip_id: str, session: SessionDep, blobs: BlobsDep) -> Response:
    """Delete a clip; it leaves listings and search results at once, and its stored files go.

    The file (and an AMC's skeleton) is removed from the store unless another clip holds the
    same bytes.
    """
    clips.delete_clip(session, clip_id, blobs)
    return Response(status_code=204)


@router.get(
    "/{clip_id}/file",
    summary="Download the original file",
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": {}}, "description": "The uploaded bytes."},
        **_NOT_FOUND,
    },
)
def read_clip_file(clip_id: str, session: SessionDep, blobs: BlobsDep) -> Response:
    """Return the bytes as uploaded (for an AMC, the .amc; its skeleton is not included)."""
    stored = clips.clip_file(session, blobs, clip_id)
    disposition = f"attachment; filename=\"{stored.filename}\"; filename*=UTF-8''" + quote(
        stored.filename_utf8 or stored.filename, safe=""
    )
    return Response(
        content=stored.data,
        media_type="application/octet-stream",
        headers={"Content-Disposition": disposition, "X-Content-Type-Options": "nosniff"},
    )
