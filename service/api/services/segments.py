"""Use cases of segment search (issue 16): the nearest time ranges inside the stored clips.

A query is a stored clip (its embedding, as clip search uses it), a time range of a stored clip
(the window vector of exactly that range, computed from the clip's stored file as its windows
were), or an uploaded file (its clip vector). The query and every window are embedded under one
:class:`~service.core.index.IndexSnapshot` (its model's scale and ``W``, or the Euclidean scale),
so the answer names one model version, as clip search does. The window index ranks the windows
exactly among the windows of a scale near the query's duration
(:func:`kinemetric.features.windows.scale_mask`: a 4 s query meets the 4 s windows, not a 1 s part
of its motion) and suppresses the overlapping windows of one moment of one clip
(:meth:`service.core.window_index.WindowIndex.search`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from service.api.errors import Conflict, NotFound, PayloadTooLarge, UnprocessableEntity
from service.api.inputs import shown
from service.api.schemas import SearchIn, SearchQuery, SearchSegmentHit, SearchSegmentsOut
from service.api.services.clips import ClipUpload
from service.api.services.search import clip_id_of_name, effective_metric, upload_features
from service.core.blobstore import BlobNotFound, BlobStore
from service.core.db.enums import ClipStatus
from service.core.db.repositories import ClipRepository
from service.core.features import feature_config
from service.core.index import IndexSnapshot, SearchIndex, row_problem
from service.core.refine import DEFAULT_CANDIDATES, FramesCache, TakeFrames, refine_hits
from service.core.window_index import WindowHits
from service.core.windows import WINDOW_SPEC

__all__ = [
    "MAX_RANGE_S",
    "NMS_IOU",
    "REFINE_DEFAULT",
    "Refine",
    "search_segments_by_clip",
    "search_segments_by_upload",
]

log = logging.getLogger(__name__)

NMS_IOU = 0.5
"""Temporal IoU above which a window is suppressed by a better hit of the same clip (the
setting of the segment evaluation, docs/RESULTS.md "Segment search")."""

REFINE_DEFAULT = False
"""Whether a segment search refines its best hits unless the request says. Off: on the dev takes
refining 20 hits raises the R-precision of distinct pieces (+0.036 +- 0.009) and precision at 5
hardly (+0.011 +- 0.006), at 12-30 ms of one core per refined hit against a few ms for the whole
first pass (docs/RESULTS.md, "Refining segment hits")."""

_FRAMES = FramesCache()
"""Parsed frames of recently refined clips, by file hash (this process's)."""

_END_SLACK_S = 1.0 / 30.0
"""A query range may end this much past the clip's duration (one frame at 30 fps)."""
MAX_RANGE_S = 4.0 * max(WINDOW_SPEC.scales_s)
"""Longest query range (64 s): duration matching compares a longer one with the 16 s windows
only, and its frames are computed per query (GPD of the range)."""


@dataclass(frozen=True)
class _QueryClip:
    public_id: str
    name: str
    format: str
    sha256: str
    skeleton_sha256: str | None
    duration_s: float
    frames: int = 0


def _ready_clip(
    index: SearchIndex, session_factory: sessionmaker[Session], clip_id: str
) -> tuple[IndexSnapshot, _QueryClip]:
    """Read the query clip and a snapshot that indexes it; 404 / 409 as clip search answers."""
    snapshot = index.current()
    with session_factory() as session, session.begin():
        clip = ClipRepository(session).get_by_public_id(clip_id)
        if clip is None:
            raise NotFound(f"no clip {shown(clip_id)}")
        if clip.status != ClipStatus.READY:
            hint = f": {clip.error}" if clip.status == ClipStatus.FAILED and clip.error else ""
            raise Conflict(f"clip {shown(clip_id)} is {clip.status}, not ready{hint or '; retry'}")
        ref = _QueryClip(
            clip.public_id,
            clip.name,
            clip.format,
            clip.sha256,
            clip.skeleton_sha256,
            float(clip.duration_s or 0.0),
        )
    if clip_id not in snapshot:
        snapshot = index.current()  # it became ready after the snapshot was taken
        if clip_id not in snapshot:
            raise Conflict(
                f"clip {shown(clip_id)} is ready but has no {snapshot.descriptor} vector, the "
                "descriptor search uses now (a reindex has not reached it); retry later"
            )
    return snapshot, ref


def _check_range(clip: _QueryClip, start_s: float, end_s: float) -> None:
    """Refuse a query range outside the clip (422 naming the field and the clip's duration)."""
    for name, value in (("start_s", start_s), ("end_s", end_s)):
        if not math.isfinite(value):
            raise UnprocessableEntity(f"{name}: must be a finite number of seconds, got {value}")
    if start_s < 0:
        raise UnprocessableEntity(f"start_s: must be >= 0, got {start_s:g}")
    if end_s <= start_s:
        raise UnprocessableEntity(f"end_s: must be after start_s ({start_s:g}), got {end_s:g}")
    if start_s >= clip.duration_s:
        raise UnprocessableEntity(
            f"start_s: {start_s:g} s is not inside clip {clip.public_id}, which lasts "
            f"{clip.duration_s:.3f} s"
        )
    if end_s > clip.duration_s + _END_SLACK_S:
        raise UnprocessableEntity(
            f"end_s: {end_s:g} s is past the end of clip {clip.public_id}, which lasts "
            f"{clip.duration_s:.3f} s"
        )
    length = min(end_s, clip.duration_s) - start_s
    if length > MAX_RANGE_S:
        raise UnprocessableEntity(
            f"end_s: a query range lasts at most {MAX_RANGE_S:g} s (4 x the longest window, "
            f"{max(WINDOW_SPEC.scales_s):g} s), got {length:g} s; "
            "a range that long meets only the longest windows: query a shorter part, or the "
            "whole clip with no range"
        )


def _take_of(
    blobs: BlobStore, clip: _QueryClip, descriptor: str, max_frames: int | None
) -> TakeFrames:
    """Return the clip's parsed frames, from the cache or its stored file.

    Raises BlobNotFound when the motion file or the ASF is lost from the store (kept frames do
    not hide it).
    """
    from service.core.windows import take_frames

    for sha in (clip.sha256, clip.skeleton_sha256):
        if sha is not None and not blobs.exists(sha):
            raise BlobNotFound(sha)

    def load() -> TakeFrames:
        data = blobs.read_bytes(clip.sha256)
        skeleton = blobs.read_bytes(clip.skeleton_sha256) if clip.skeleton_sha256 else None
        return take_frames(
            data, format=clip.format, skeleton=skeleton, name=clip.name,
            descriptor=descriptor, max_frames=max_frames,
        )  # fmt: skip

    # Parsed once per file and kept (the range query and the refine stage read the same cache):
    # the next range of the same take costs only its own frames.
    return _FRAMES.get((clip.sha256, clip.skeleton_sha256), load)


def _range_query(
    snapshot: IndexSnapshot,
    blobs: BlobStore,
    clip: _QueryClip,
    metric: str,
    start_s: float,
    end_s: float,
    max_frames: int | None,
) -> np.ndarray:
    """Embed the window vector of one range of a stored clip, computed from its file."""
    from kinemetric.errors import MotionParseError
    from service.core.windows import range_vector_of

    _check_range(clip, start_s, end_s)
    try:
        take = _take_of(blobs, clip, snapshot.descriptor, max_frames)
        raw = range_vector_of(
            take, descriptor=snapshot.descriptor, start_s=start_s,
            end_s=min(end_s, clip.duration_s),
        )  # fmt: skip
    except BlobNotFound as exc:
        raise NotFound(f"the file of clip {clip.public_id} is missing from the store") from exc
    except MotionParseError:
        raise  # mapped to 422 with the parser's message
    except ValueError as exc:  # too short a range, or a descriptor this version cannot compute
        raise UnprocessableEntity(f"start_s/end_s: {exc}") from exc
    except MemoryError:
        raw = None  # answered below, once the failed attempt's arrays are freed
    if raw is None:
        raise PayloadTooLarge(
            f"start_s/end_s: computing the range {start_s:g}-{end_s:g} s of clip "
            f"{clip.public_id} ran out of memory on the server; send a shorter range"
        )
    return _embedded(snapshot, raw, metric, f"the range {start_s:g}-{end_s:g} s of {clip.name}")


def _embedded(snapshot: IndexSnapshot, raw: np.ndarray, metric: str, what: str) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):  # checked just below
        vector = snapshot.embed(raw, metric)
    problem = row_problem(raw) or row_problem(vector)
    if problem is not None:
        raise UnprocessableEntity(f"{what}: the motion's features cannot be searched ({problem})")
    return vector


@dataclass(frozen=True)
class Refine:
    """The second stage of a segment search: refine the first ``candidates`` hits' ranges.

    ``session_factory`` and ``blobs`` read the hits' clips and stored files; ``max_frames`` is
    ``KINEMETRIC_MAX_FRAMES`` (a stored file is parsed as at ingestion).
    """

    candidates: int
    session_factory: sessionmaker[Session]
    blobs: BlobStore
    max_frames: int | None = None


def _refined(
    snapshot: IndexSnapshot,
    metric: str,
    vector: np.ndarray,
    hits: WindowHits,
    refine: Refine,
    k: int,
    exclude: tuple[str, float, float] | None,
) -> tuple[WindowHits, int]:
    """Refine the first pass's best hits from their clips' frames (:mod:`service.core.refine`)."""
    from kinemetric.errors import MotionParseError

    wanted = list(dict.fromkeys(hits.clip_ids[: refine.candidates]))
    with refine.session_factory() as session, session.begin():
        clips = {
            cid: _QueryClip(
                c.public_id,
                c.name,
                c.format,
                c.sha256,
                c.skeleton_sha256,
                float(c.duration_s or 0.0),
                _source_frames(c.frames, c.duration_s),
            )
            for cid, c in ClipRepository(session).get_many_by_public_id(wanted).items()
        }

    def parse_cost(clip_id: str) -> int:
        clip = clips.get(clip_id)
        if clip is None or (clip.sha256, clip.skeleton_sha256) in _FRAMES:
            return 0
        return clip.frames

    def frames_of(clip_id: str) -> TakeFrames | None:
        clip = clips.get(clip_id)
        if clip is None:  # deleted since the snapshot: its hit stays as it is
            log.warning("segment hit of clip %s not refined: the clip was deleted", clip_id)
            return None
        problem = "out of memory"
        try:
            return _take_of(refine.blobs, clip, snapshot.descriptor, refine.max_frames)
        except (BlobNotFound, MotionParseError, ValueError) as exc:
            problem = str(exc)
        except MemoryError:
            pass  # logged below, once the failed attempt's arrays are freed
        log.warning("segment hit of clip %s not refined: %s", clip_id, problem)
        return None

    q = np.asarray(vector, dtype=np.float64)

    def score(raw: np.ndarray) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):
            emb = np.asarray(snapshot.embed(raw, metric), dtype=np.float64)
        return np.sqrt(((emb - q) ** 2).sum(axis=1))

    out = refine_hits(
        hits, frames_of, score, k=k, candidates=refine.candidates,
        descriptor=snapshot.descriptor, iou=NMS_IOU, exclude=exclude,
        fps=feature_config(snapshot.descriptor).fps, parse_cost=parse_cost,
    )  # fmt: skip
    return out.hits, out.refined


def _source_frames(frames: int | None, duration_s: float | None) -> int:
    """Frames a parse of a clip's file reads, from its row (120 fps when only its length is)."""
    return int(frames) if frames else int(math.ceil((duration_s or 0.0) * 120))


def _answer(
    snapshot: IndexSnapshot,
    metric: str,
    vector: np.ndarray,
    *,
    k: int,
    label: str | None,
    exclude: tuple[str, float, float] | None,
    query: SearchQuery,
    query_s: float,
    refine: Refine | None = None,
) -> SearchSegmentsOut:
    windows = snapshot.windows(metric)
    allowed = None
    if label is not None:
        allowed = np.asarray([snapshot.labels.get(c) == label for c in windows.clip_ids], bool)
    first = k if refine is None else k + refine.candidates  # k left after suppressing again
    hits = windows.search(
        vector, first, allowed_clips=allowed, exclude=exclude, iou=NMS_IOU, query_s=query_s
    )
    refined = 0
    if refine is not None and len(hits.clip_ids):
        hits, refined = _refined(snapshot, metric, vector, hits, refine, k, exclude)
    results = [
        SearchSegmentHit(
            clip_id=cid,
            start_s=round(float(a), 4),
            end_s=round(float(b), 4),
            distance=float(d),
            label=snapshot.labels.get(cid),
            name=snapshot.names.get(cid, ""),
        )
        for cid, a, b, d in zip(
            hits.clip_ids, hits.start_s, hits.end_s, hits.distances, strict=True
        )
    ]
    return SearchSegmentsOut(
        model_version=snapshot.model_version,
        descriptor=snapshot.descriptor,
        metric=metric,  # type: ignore[arg-type]
        query=query,
        results=results,
        windows=windows.size,
        clips_without_windows=snapshot.size - len(windows.clip_ids),
        refined=refined,
    )


def search_segments_by_clip(
    index: SearchIndex,
    session_factory: sessionmaker[Session],
    blobs: BlobStore,
    request: SearchIn,
    *,
    max_frames: int | None = None,
) -> SearchSegmentsOut:
    """Find the time ranges nearest to a stored clip, or to a range of it.

    Parameters
    ----------
    index : SearchIndex
        The replica's index.
    session_factory : sessionmaker
        Opens sessions on the service database.
    blobs : BlobStore
        The blob store (the clip's file, for a range query).
    request : SearchIn
        ``clip_id``, ``k``, ``metric``, ``label``, ``exclude_self``, ``start_s`` /
        ``end_s`` for a range query, and ``refine`` / ``refine_candidates`` (the second stage,
        :mod:`service.core.refine`).
    max_frames : int, optional
        ``KINEMETRIC_MAX_FRAMES``.

    Returns
    -------
    SearchSegmentsOut
        At most ``k`` ranges, nearest first, one per moment of a clip.

    Raises
    ------
    NotFound
        No live clip has the id (or its stored file is missing, for a range query).
    Conflict
        The clip is not ``ready``, or has no vector of the descriptor search uses.
    UnprocessableEntity
        The range is outside the clip, reversed, too short, or its features cannot be ranked.
    """
    clip_id = request.clip_id
    if clip_id is None and request.clip_name is not None:
        clip_id = clip_id_of_name(session_factory, request.clip_name)
    if clip_id is None:  # SearchIn refuses positive with segments
        raise UnprocessableEntity("target 'segments' takes a clip_id or clip_name query")
    snapshot, clip = _ready_clip(index, session_factory, clip_id)
    metric = effective_metric(snapshot, request.metric)
    if request.start_s is not None and request.end_s is not None:
        start_s, end_s = float(request.start_s), float(request.end_s)
        vector = _range_query(snapshot, blobs, clip, metric, start_s, end_s, max_frames)
        query = SearchQuery(
            clip_id=clip.public_id, clip_name=request.clip_name, start_s=start_s, end_s=end_s
        )
        query_s = min(end_s, clip.duration_s) - start_s
    else:
        found = snapshot.index_for(metric).vector(clip.public_id)
        if found is None:  # pragma: no cover - names and indexes come from the same rows
            raise Conflict(f"clip {shown(clip.public_id)} is not indexed; retry")
        vector = found
        start_s, end_s = -math.inf, math.inf  # the whole clip
        query = SearchQuery(clip_id=clip.public_id, clip_name=request.clip_name)
        query_s = clip.duration_s
    return _answer(
        snapshot,
        metric,
        vector,
        k=request.k,
        label=request.label,
        exclude=(clip.public_id, start_s, end_s) if request.exclude_self else None,
        query=query,
        query_s=max(query_s, 1e-3),
        refine=_refine_of(
            request.refine, request.refine_candidates, session_factory, blobs, max_frames
        ),
    )


def _refine_of(
    refine: bool | None,
    candidates: int | None,
    session_factory: sessionmaker[Session] | None,
    blobs: BlobStore | None,
    max_frames: int | None,
) -> Refine | None:
    """Return the second stage a request asks for (None: the first pass only)."""
    on = REFINE_DEFAULT if refine is None else refine
    if candidates is not None and not on:
        raise UnprocessableEntity(
            "refine_candidates: goes with refine: true (without it no hit is refined)"
        )
    if not on or session_factory is None or blobs is None:
        return None
    return Refine(candidates or DEFAULT_CANDIDATES, session_factory, blobs, max_frames)


def search_segments_by_upload(
    index: SearchIndex,
    upload: ClipUpload,
    *,
    k: int,
    metric: str,
    label: str | None,
    max_frames: int | None = None,
    refine: bool | None = None,
    refine_candidates: int | None = None,
    session_factory: sessionmaker[Session] | None = None,
    blobs: BlobStore | None = None,
) -> SearchSegmentsOut:
    """Embed an uploaded clip on the fly (it is not stored) and find its nearest time ranges.

    ``refine`` (None: :data:`REFINE_DEFAULT`) and ``refine_candidates`` as for a stored-clip
    query; refining reads the hits' clips through ``session_factory`` and ``blobs`` (without
    them, no refinement). Raises what :func:`service.api.services.search.search_by_upload`
    raises, for the same reasons.
    """
    snapshot = index.current()
    features = upload_features(snapshot, upload, max_frames=max_frames)
    used = effective_metric(snapshot, metric)
    vector = _embedded(snapshot, features.vector, used, upload.name)
    return _answer(
        snapshot,
        used,
        vector,
        k=k,
        label=label,
        exclude=None,
        query=SearchQuery(name=upload.name),
        query_s=max(features.frames / features.fps if features.fps > 0 else 0.0, 1e-3),
        refine=_refine_of(refine, refine_candidates, session_factory, blobs, max_frames),
    )
