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
    ClipItems,
    ClipOut,
    ClipPatch,
    ClipUploadForm,
    Page,
    SearchFilter,
    filter_problems,
)
from service.api.services import clips
from service.api.state import state_of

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
) -> Page[ClipOut]:
    """Return clips in upload order, one page at a time; follow `next_cursor` until null.

    The filter parameters are those of search's `filter` object (all must hold); they are
    applied in the query, so every page is full until the last.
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
    )
    return Page[ClipOut](items=items, next_cursor=next_cursor)


@router.get("/{clip_id}", summary="Get a clip", responses=_NOT_FOUND)
def read_clip(clip_id: str, session: SessionDep) -> ClipOut:
    """Return one clip: status, error (when failed), frames, fps and skeleton mapping."""
    return clips.get_clip(session, clip_id)


@router.patch("/{clip_id}", summary="Relabel or rename a clip", responses=_NOT_FOUND)
def update_clip(clip_id: str, patch: ClipPatch, session: SessionDep) -> ClipOut:
    """Change `label` (null removes it) and/or `name`.

    Labels feed the next training; search results and the `label` filter see the change at once.
    """
    return clips.patch_clip(session, clip_id, patch)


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
