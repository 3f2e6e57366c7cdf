"""Use cases of search: k-NN by a stored clip, or by an uploaded file embedded on the fly.

Both take one :class:`~service.core.index.IndexSnapshot` at the start and compute the whole answer
from it, so the ``model_version`` an answer names is the one that produced every distance in it,
whatever model switch happens meanwhile.
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from service.api.errors import Conflict, NotFound, PayloadTooLarge, UnprocessableEntity
from service.api.inputs import shown
from service.api.schemas import MAX_K, SearchHit, SearchIn, SearchOut, SearchQuery
from service.api.services.clips import ClipUpload
from service.api.services.explain import explain_hits
from service.core.db.enums import ClipStatus
from service.core.db.repositories import ClipRepository
from service.core.index import IndexSnapshot, SearchIndex, row_problem

__all__ = [
    "check_k",
    "effective_metric",
    "out_of_memory_message",
    "search_by_clip",
    "search_by_upload",
]


def effective_metric(snapshot: IndexSnapshot, requested: str) -> str:
    """Return the metric an answer uses: ``learned`` falls back to ``euclidean`` without model."""
    if requested == "learned" and snapshot.model is None:
        return "euclidean"
    return requested


def _answer(
    snapshot: IndexSnapshot,
    metric: str,
    vector: np.ndarray,
    *,
    k: int,
    label: str | None,
    exclude: Collection[str] | None,
    query: SearchQuery,
    explain_top: int | None = None,
    query_vector: np.ndarray | None = None,
) -> SearchOut:
    """Rank, then (with ``explain_top``) explain each hit from its raw vector and the query's.

    ``query_vector`` is the raw query vector of an upload; a stored query clip's is read with
    the hits' (``query.clip_id``).
    """
    ids, distances = snapshot.index_for(metric).search(vector, k, label=label, exclude=exclude)
    hits = [
        SearchHit(
            clip_id=str(cid),
            distance=float(dist),
            label=snapshot.labels.get(str(cid)),
            name=snapshot.names.get(str(cid), ""),
        )
        for cid, dist in zip(ids, distances, strict=True)
    ]
    if explain_top is not None:
        why = explain_hits(
            snapshot,
            metric,
            [h.clip_id for h in hits],
            top=explain_top,
            query_vector=query_vector,
            query_clip=query.clip_id,
        )
        for hit, groups in zip(hits, why, strict=True):
            hit.explain = groups  # the hits are this answer's own
    return SearchOut(
        model_version=snapshot.model_version,
        descriptor=snapshot.descriptor,
        metric=metric,  # type: ignore[arg-type]
        query=query,
        results=hits,
    )


def search_by_clip(
    index: SearchIndex, session_factory: sessionmaker[Session], request: SearchIn
) -> SearchOut:
    """Find the clips nearest to a stored, ready clip.

    Raises
    ------
    NotFound
        When no live clip has the id.
    Conflict
        When the clip exists but is not ``ready`` (queued, processing or failed).
    """
    snapshot = index.current()
    if request.clip_id not in snapshot:
        with session_factory() as session, session.begin():
            clip = ClipRepository(session).get_by_public_id(request.clip_id)
            if clip is None:
                raise NotFound(f"no clip {shown(request.clip_id)}")
            status, error = clip.status, clip.error
        if status != ClipStatus.READY:
            hint = (
                f": {error}"
                if status == ClipStatus.FAILED and error
                else "; retry once it is ready"
            )
            raise Conflict(f"clip {shown(request.clip_id)} is {status}, not ready{hint}")
        snapshot = index.current()  # it became ready after the snapshot was taken
        if request.clip_id not in snapshot:
            raise Conflict(
                f"clip {shown(request.clip_id)} is ready but has no {snapshot.descriptor} "
                "vector, the descriptor search uses now (a reindex has not reached it, or failed "
                "on it: see the clip's error); retry later"
            )
    metric = effective_metric(snapshot, request.metric)
    vector = snapshot.index_for(metric).vector(request.clip_id)
    if vector is None:  # pragma: no cover - names and indexes are built from the same rows
        raise Conflict(f"clip {shown(request.clip_id)} is not indexed; retry")
    return _answer(
        snapshot,
        metric,
        vector,
        k=request.k,
        label=request.label,
        exclude={request.clip_id} if request.exclude_self else None,
        query=SearchQuery(clip_id=request.clip_id),
        explain_top=request.explain_top if request.explain else None,
    )


def check_k(k: int, max_k: int) -> None:
    """Refuse ``k`` outside 1..``max_k`` with a 422 that names the cap and its setting."""
    if not 1 <= k <= max_k:
        cap = f" (KINEMETRIC_SEARCH_MAX_K={max_k})" if max_k != MAX_K else ""
        raise UnprocessableEntity(f"k must be an integer in 1..{max_k}{cap}, got {k}")


def out_of_memory_message(upload: ClipUpload) -> str:
    """Return the 413 message for an uploaded clip whose features ran out of memory."""
    return (
        f"{upload.name}: computing the features of this {len(upload.data):,}-byte "
        f"{upload.format} file ran out of memory on the server; send a shorter clip"
    )


def search_by_upload(
    index: SearchIndex,
    upload: ClipUpload,
    *,
    k: int,
    metric: str,
    label: str | None,
    max_frames: int | None = None,
    explain_top: int | None = None,
) -> SearchOut:
    """Embed an uploaded clip on the fly (it is not stored) and find its nearest clips.

    The file's vector is computed for the descriptor of the snapshot that answers (the active
    model's, else the catalog's Euclidean one), so the query and the library are always compared
    under one descriptor.

    Parameters
    ----------
    index : SearchIndex
        The replica's index.
    upload : ClipUpload
        The query file.
    k, metric, label
        As for :func:`search_by_clip`.
    max_frames : int, optional
        Most frames after resampling to 30 fps (``KINEMETRIC_MAX_FRAMES``); None: no cap.
    explain_top : int, optional
        Explain each hit with this many feature groups (``explain``); None: no explanation.

    Raises
    ------
    kinemetric.errors.ClipTooLongError
        When the clip has more than ``max_frames`` frames (mapped to 413 naming the limit).
    kinemetric.errors.MotionParseError
        When the file cannot be parsed (mapped to 422 with the parser's message).
    UnprocessableEntity
        When the query's vector is not finite or beyond float32 (it could not be ranked).
    PayloadTooLarge
        When computing its features runs out of memory.
    Conflict
        When search uses a descriptor this version of the library cannot compute (a model
        trained by an older version: reindex and retrain).
    """
    from kinemetric.pipeline import extract_features
    from service.core.features import feature_config

    snapshot = index.current()
    try:
        config = feature_config(snapshot.descriptor, max_frames=max_frames)
    except ValueError as exc:
        raise Conflict(
            f"search uses descriptor {snapshot.descriptor}, which this version cannot compute "
            f"for an uploaded file ({exc}); search by a stored clip, or reindex and retrain"
        ) from exc
    out_of_memory = False
    try:
        features = extract_features(
            upload.data,
            format=upload.format,
            skeleton=upload.skeleton,
            name=upload.name,
            config=config,
            with_sketch=False,  # a query is never stored: its sketch would go unused
        )
    except MemoryError:
        out_of_memory = True  # answered below, once the failed attempt's arrays are freed
    if out_of_memory:
        raise PayloadTooLarge(out_of_memory_message(upload))
    used = effective_metric(snapshot, metric)
    with np.errstate(over="ignore", invalid="ignore"):  # checked just below
        vector = snapshot.embed(features.vector, used)
    problem = row_problem(features.vector) or row_problem(vector)
    if problem is not None:
        raise UnprocessableEntity(
            f"{upload.name}: the motion's features cannot be searched ({problem}); the file "
            "most likely holds an absurd coordinate"
        )
    return _answer(
        snapshot,
        used,
        vector,
        k=k,
        label=label,
        exclude=None,
        query=SearchQuery(name=upload.name),
        explain_top=explain_top,
        query_vector=features.vector,
    )
