"""The motion of a clip as canonical joint positions, for drawing it (the web UI's stick figures).

- ``GET /v1/clips/{id}/skeleton?fps=30&max_frames=900`` reads the clip's stored file (and ASF)
  again and answers the 15 canonical joints per frame, resampled to ``fps``.
- ``POST /v1/skeleton`` does the same for an uploaded file that is not stored (the query of a
  search by upload), multipart ``file`` (+ ``skeleton`` for an AMC), ``fps``, ``max_frames``.

A clip longer than ``max_frames`` frames at ``fps`` is thinned evenly to ``max_frames`` frames and
the answer's ``fps`` says the rate actually sent, so playing it at that rate keeps real time.
Coordinates are rounded to millimetres. Answers are cached per content (a clip's bytes never
change), in memory and through ``ETag``.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from kinemetric.errors import ClipTooLongError
from kinemetric.io.skeleton import CANONICAL_JOINTS, CANONICAL_PARENTS
from service.api.deps import BlobsDep, SessionDep, require_api_key
from service.api.errors import Conflict, NotFound, PayloadTooLarge, UnprocessableEntity
from service.api.inputs import AsciiFloat, AsciiInt, FormFloat, FormInt, shown
from service.api.routes._forms import multipart_body, parse_form, read_form
from service.api.schemas import FilePart, FormModel
from service.api.services.clips import prepare_upload
from service.api.state import state_of
from service.core.blobstore import BlobNotFound
from service.core.db.enums import ClipStatus
from service.core.db.repositories import ClipRepository

__all__ = [
    "DEFAULT_FPS",
    "DEFAULT_MAX_FRAMES",
    "MAX_FPS",
    "MAX_FRAMES_LIMIT",
    "SkeletonCache",
    "SkeletonFramesOut",
    "router",
    "skeleton_frames",
]

DEFAULT_FPS = 30.0
MAX_FPS = 120.0
DEFAULT_MAX_FRAMES = 900
MAX_FRAMES_LIMIT = 3600
DECIMALS = 3
CACHE_ENTRIES = 64
_VERSION = "1"  # bump when the answer for the same bytes changes, to invalidate ETags

log = logging.getLogger(__name__)

router = APIRouter(prefix="/v1", tags=["clips"], dependencies=[Depends(require_api_key)])


class SkeletonFramesOut(BaseModel):
    """Canonical joint positions of a clip, frame by frame."""

    clip_id: str | None = Field(description="The clip, or null for an uploaded file.")
    name: str | None = Field(default=None, description="The clip's or the uploaded file's name.")
    fps: float = Field(
        description="Frame rate of `frames`: the requested fps, the file's own when lower, "
        "or less when the clip was thinned to `max_frames`."
    )
    duration_s: float = Field(description="Duration of the motion in seconds.")
    joints: list[str] = Field(description="The 15 canonical joint names, in order.")
    parents: list[int] = Field(description="Parent index of each joint, -1 for the root.")
    frames: list[list[list[float]]] = Field(
        description="(n_frames, 15, 3): joint positions in metres, Y-up, rounded to millimetres."
    )
    start_s: float = Field(
        default=0.0,
        description="Time of the first frame in the clip, seconds: the `start_s` asked for "
        "(a segment), else 0 (added with issue 16).",
    )
    clip_duration_s: float | None = Field(
        default=None,
        description="Duration of the whole clip, seconds (differs from `duration_s` for a "
        "segment; added with issue 16).",
    )


@dataclass(frozen=True, eq=False)
class _Frames:
    positions: np.ndarray  # (n_frames, 15, 3) float32, metres, rounded
    fps: float
    duration_s: float
    start_s: float = 0.0
    clip_duration_s: float | None = None


def skeleton_frames(
    data: bytes,
    *,
    format: str,
    skeleton: bytes | None,
    fps: float,
    max_frames: int,
    name: str | None = None,
    max_clip_frames: int | None = None,
    segment: tuple[float, float] | None = None,
) -> tuple[np.ndarray, float, float]:
    """Compute the canonical joint positions of a motion file, ready to send.

    Parameters
    ----------
    data : bytes
        The motion file.
    format : str
        Its format (``"bvh"``, ``"amc"``, ``"c3d"``, ``"joints"``).
    skeleton : bytes or None
        The ASF skeleton of an AMC.
    fps : float
        Frame rate to decimate to (a clip recorded slower keeps its own rate).
    max_frames : int
        Most frames to return; a longer motion is thinned evenly.
    name : str, optional
        The clip's name, for the parser's messages.
    max_clip_frames : int, optional
        Most frames the clip may have after resampling to 30 fps (``KINEMETRIC_MAX_FRAMES``, as
        for ingestion); None: no cap.
    segment : tuple of (float, float), optional
        ``(start_s, end_s)``: only the frames of that time range (checked by the caller
        against the clip's duration), before any thinning.

    Returns
    -------
    positions : ndarray of shape (n_frames, 15, 3)
        float32 joint positions in metres, Y-up, rounded to millimetres, ``n_frames <= max_frames``.
    fps : float
        Frame rate of ``positions``: ``fps``, the file's own rate when lower, or less when
        thinned to ``max_frames``.
    duration_s : float
        Duration of the motion in seconds.

    Raises
    ------
    kinemetric.errors.ClipTooLongError
        When the clip has more than ``max_clip_frames`` frames at 30 fps (413, naming the limit).
    kinemetric.errors.MotionParseError
        When the file does not parse (the HTTP layer answers 422 with the message).
    PayloadTooLarge
        When reading the motion runs out of memory (413).
    """
    from kinemetric.pipeline import canonical_positions, resample_indices

    out_of_memory = False
    try:
        canonical = canonical_positions(data, format=format, skeleton=skeleton, name=name, fps=fps)
    except MemoryError:
        out_of_memory = True  # answered below, once the failed attempt's arrays are freed
    if out_of_memory:
        raise PayloadTooLarge(
            f"{name or 'the clip'}: reading the motion of this {len(data):,}-byte {format} file "
            "ran out of memory on the server; send a shorter clip"
        )
    source = canonical.source
    n_30fps = int(resample_indices(source.n_frames, source.fps, 30.0).size)
    if max_clip_frames is not None and n_30fps > max_clip_frames:
        raise ClipTooLongError(
            f"the clip has {n_30fps} frames after resampling to 30 fps ({source.n_frames} at "
            f"{source.fps:g} fps); at most {max_clip_frames} are accepted: cut it into shorter "
            "clips",
            path=name or "<clip>",
        )
    positions = canonical.positions  # (n_frames, 15, 3); a slower clip keeps its own rate
    fps = float(canonical.fps)
    if segment is not None:  # the frames of one time range only (a segment search hit)
        a, b = segment_frames(segment, fps, int(positions.shape[0]))
        positions = positions[a:b]
    n_frames = int(positions.shape[0])
    duration_s = n_frames / fps if fps > 0 else 0.0
    if n_frames > max_frames:
        keep = np.round(np.linspace(0, n_frames - 1, max_frames)).astype(np.intp)
        positions = positions[keep]
        fps = max_frames / duration_s
    positions = np.round(positions, DECIMALS).astype(np.float32)
    positions[~np.isfinite(positions)] = 0.0  # JSON has no NaN; a lost joint sits at the origin
    return positions, float(fps), float(duration_s)


class SkeletonCache:
    """A small thread-safe LRU of computed positions, keyed by content and parameters.

    Parameters
    ----------
    entries : int
        Most answers kept (a 30 s clip at 30 fps is about 160 KB).
    """

    def __init__(self, entries: int = CACHE_ENTRIES) -> None:
        self._entries = entries
        self._items: OrderedDict[str, _Frames] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: str) -> _Frames | None:
        """Return the cached answer for ``key``, or None."""
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
            return hit

    def put(self, key: str, value: _Frames) -> None:
        """Keep ``value`` under ``key``, dropping the least recently used entry when full."""
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self._entries:
                self._items.popitem(last=False)


def _cache(request: Request) -> SkeletonCache:
    # The cache lives on app.state beside the app's other objects, created on first use so that
    # create_app needs to know nothing about it.
    state = request.app.state
    cache = getattr(state, "skeleton_cache", None)
    if cache is None:
        cache = state.skeleton_cache = SkeletonCache()
    return cache


def _key(*parts: object) -> str:
    return hashlib.sha256(":".join(str(p) for p in (_VERSION, *parts)).encode()).hexdigest()


def segment_frames(segment: tuple[float, float], fps: float, n_frames: int) -> tuple[int, int]:
    """Return the frames ``[a, b)`` of a time range at ``fps`` (at least 2 frames).

    Raises
    ------
    UnprocessableEntity
        When the range holds fewer than 2 frames of the clip.
    """
    from service.core.windows import range_frames

    a, b = range_frames(segment[0], segment[1], fps, n_frames)
    if b - a < 2:
        raise UnprocessableEntity(
            f"start_s/end_s: the range {segment[0]:g}-{segment[1]:g} s holds {max(b - a, 0)} "
            f"frame(s) at {fps:g} fps; a motion needs at least 2"
        )
    return a, b


def _check_segment(start_s: float | None, end_s: float | None, duration_s: float) -> None:
    """Refuse a range that is half given, reversed or outside the clip (422 naming it)."""
    if start_s is None and end_s is None:
        return
    if start_s is None or end_s is None:
        raise UnprocessableEntity("start_s and end_s go together: give both, or neither")
    if not (math.isfinite(start_s) and math.isfinite(end_s)):
        raise UnprocessableEntity("start_s/end_s: must be finite numbers of seconds")
    if start_s < 0 or end_s <= start_s:
        raise UnprocessableEntity(
            f"start_s/end_s: need 0 <= start_s < end_s, got {start_s:g} and {end_s:g}"
        )
    if start_s >= duration_s or end_s > duration_s + 1 / 30:
        raise UnprocessableEntity(
            f"start_s/end_s: {start_s:g}-{end_s:g} s is not inside the clip, which lasts "
            f"{duration_s:.3f} s"
        )


def _answer(frames: _Frames, *, clip_id: str | None, name: str | None) -> SkeletonFramesOut:
    return SkeletonFramesOut(
        clip_id=clip_id,
        name=name,
        fps=round(frames.fps, 6),
        duration_s=round(frames.duration_s, 6),
        start_s=round(frames.start_s, DECIMALS),  # milliseconds, as the positions' millimetres
        clip_duration_s=(
            None if frames.clip_duration_s is None else round(frames.clip_duration_s, DECIMALS)
        ),
        joints=list(CANONICAL_JOINTS),
        parents=list(CANONICAL_PARENTS),
        # float32 keeps the cache small; back in float64 each value prints with 3 decimals
        frames=np.round(frames.positions.astype(np.float64), DECIMALS).tolist(),
    )


SecondsQuery = Annotated[
    AsciiFloat | None,
    Query(description="With the other: only the frames of this time range, seconds (issue 16)."),
]
FpsQuery = Annotated[
    AsciiFloat, Query(gt=0, le=MAX_FPS, description="Frame rate to resample the motion to.")
]
MaxFramesQuery = Annotated[
    AsciiInt,
    Query(ge=2, le=MAX_FRAMES_LIMIT, description="Most frames to send; longer clips are thinned."),
]


@router.get(
    "/clips/{clip_id}/skeleton",
    response_model=SkeletonFramesOut,
    responses={
        304: {"description": "Not modified (the `ETag` matched)."},
        404: {"description": "No such clip, or its stored file is missing."},
        409: {"description": "The clip is not `ready`."},
    },
)
def read_clip_skeleton(
    clip_id: str,
    request: Request,
    response: Response,
    session: SessionDep,
    blobs: BlobsDep,
    fps: FpsQuery = DEFAULT_FPS,
    max_frames: MaxFramesQuery = DEFAULT_MAX_FRAMES,
    start_s: SecondsQuery = None,
    end_s: SecondsQuery = None,
) -> SkeletonFramesOut | Response:
    """Return the clip's 15 canonical joints per frame, computed from its stored file.

    With `start_s` and `end_s`, only the frames of that time range (a segment search hit).
    """
    with session.begin():
        clip = ClipRepository(session).get_by_public_id(clip_id)
        if clip is None:
            raise NotFound(f"no clip {shown(clip_id)}")
        if clip.status != ClipStatus.READY:
            hint = f": {clip.error}" if clip.status == ClipStatus.FAILED and clip.error else ""
            raise Conflict(
                f"clip {shown(clip_id)} is {clip.status!r}{hint}; its motion can be drawn once "
                "it is 'ready'"
            )
        sha256, skeleton_sha256 = clip.sha256, clip.skeleton_sha256
        fmt, name = clip.format, clip.name
        clip_duration_s = float(clip.duration_s or 0.0)
    _check_segment(start_s, end_s, clip_duration_s)
    segment = None if start_s is None or end_s is None else (start_s, end_s)
    # the frames: fixed by the bytes (and the range)
    key = _key(sha256, skeleton_sha256, fps, max_frames, *(segment or ()))
    etag = _key(key, name)[:32]  # the answer: the name can change (PATCH)
    caching = {"ETag": f'"{etag}"', "Cache-Control": "private, no-cache"}
    response.headers.update(caching)
    if caching["ETag"] in {t.strip() for t in request.headers.get("if-none-match", "").split(",")}:
        return Response(status_code=304, headers=caching)
    cache = _cache(request)
    frames = cache.get(key)
    if frames is None:
        try:
            data = blobs.read_bytes(sha256)
            skeleton = blobs.read_bytes(skeleton_sha256) if skeleton_sha256 else None
        except BlobNotFound as exc:  # lost, or the clip was deleted since its row was read
            log.error("clip %s: its file is missing from the store: %s", clip_id, exc)
            raise NotFound(f"the file of clip {shown(clip_id)} is missing from the store") from exc
        positions, used_fps, duration_s = skeleton_frames(
            data,
            format=fmt,
            skeleton=skeleton,
            fps=fps,
            max_frames=max_frames,
            name=name,
            max_clip_frames=state_of(request).settings.max_frames,
            segment=segment,
        )
        start = 0.0 if segment is None else segment[0]
        frames = _Frames(positions, used_fps, duration_s, start, clip_duration_s)
        cache.put(key, frames)
    return _answer(frames, clip_id=clip_id, name=name)


class SkeletonUploadForm(FormModel):
    """The multipart form of ``POST /v1/skeleton``; other parts are ignored, as they always were."""

    model_config = ConfigDict(extra="ignore")

    file: FilePart = Field(
        description="The motion: BVH, AMC (with `skeleton`), C3D or joint arrays."
    )
    skeleton: FilePart | None = Field(
        default=None, description="The .asf skeleton of an AMC `file`."
    )
    fps: FormFloat = Field(
        default=DEFAULT_FPS, gt=0, le=MAX_FPS, description="Frame rate to resample the motion to."
    )
    max_frames: FormInt = Field(
        default=DEFAULT_MAX_FRAMES,
        ge=2,
        le=MAX_FRAMES_LIMIT,
        description="Most frames to send; longer clips are thinned.",
    )


@router.post(
    "/skeleton",
    openapi_extra=multipart_body(SkeletonUploadForm),
    responses={
        413: {
            "description": "The upload is too large, has more frames than "
            "KINEMETRIC_MAX_FRAMES, or needs more memory than the server gives one request."
        },
        415: {"description": "Not a recognised motion format."},
        422: {"description": "Form fields wrong, or the file does not parse."},
    },
)
async def read_upload_skeleton(request: Request) -> SkeletonFramesOut:
    """Return the 15 canonical joints per frame of an uploaded file, which is not stored.

    Multipart form: ``file`` (required), ``skeleton`` (the ASF of an AMC), ``fps`` (default 30),
    ``max_frames`` (default 900).
    """
    form = parse_form(SkeletonUploadForm, await read_form(request))
    upload = prepare_upload(form.file, form.skeleton, label=None, name=None)
    positions, used_fps, duration_s = await run_in_threadpool(
        skeleton_frames,
        upload.data,
        format=upload.format,
        skeleton=upload.skeleton,
        fps=form.fps,
        max_frames=form.max_frames,
        name=upload.name,
        max_clip_frames=state_of(request).settings.max_frames,
    )
    return _answer(_Frames(positions, used_fps, duration_s), clip_id=None, name=upload.name)
