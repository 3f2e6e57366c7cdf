"""Use cases of search: k-NN by a stored clip (id or name), by examples, or by an uploaded file.

Both take one :class:`~service.core.index.IndexSnapshot` at the start and compute the whole answer
from it, so the ``model_version`` an answer names is the one that produced every distance in it,
whatever model switch happens meanwhile.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from kinemetric.rocchio import combine_examples
from service.api.errors import Conflict, NotFound, PayloadTooLarge, UnprocessableEntity
from service.api.inputs import shown
from service.api.schemas import MAX_K, SearchHit, SearchIn, SearchOut, SearchQuery
from service.api.services.clips import ClipUpload
from service.core.db.enums import ClipStatus
from service.core.db.repositories import ClipRepository
from service.core.index import IndexSnapshot, SearchIndex, row_problem

__all__ = [
    "MAX_NAME_CANDIDATES",
    "check_k",
    "clip_id_of_name",
    "effective_metric",
    "out_of_memory_message",
    "search_by_clip",
    "search_by_examples",
    "search_by_upload",
    "searchable_snapshot",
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
) -> SearchOut:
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
    """Find the clips nearest to a stored, ready clip (by id or name), or to examples.

    A request with ``positive`` is answered by :func:`search_by_examples`; one with
    ``clip_name`` searches by the clip :func:`clip_id_of_name` finds.

    Raises
    ------
    NotFound
        When no live clip has the id (or the name).
    Conflict
        When the clip exists but is not ``ready`` (queued, processing or failed).
    UnprocessableEntity
        When several live clips have the name.
    """
    if request.positive is not None:
        return search_by_examples(index, session_factory, request)
    if request.clip_name is not None:
        clip_id = clip_id_of_name(session_factory, request.clip_name)
        query = SearchQuery(clip_id=clip_id, clip_name=request.clip_name)
    else:
        clip_id = str(request.clip_id)
        query = SearchQuery(clip_id=clip_id)
    snapshot = searchable_snapshot(index, session_factory, [clip_id])
    metric = effective_metric(snapshot, request.metric)
    vector = snapshot.index_for(metric).vector(clip_id)
    if vector is None:  # pragma: no cover - names and indexes are built from the same rows
        raise Conflict(f"clip {shown(clip_id)} is not indexed; retry")
    return _answer(
        snapshot,
        metric,
        vector,
        k=request.k,
        label=request.label,
        exclude={clip_id} if request.exclude_self else None,
        query=query,
    )


def searchable_snapshot(
    index: SearchIndex,
    session_factory: sessionmaker[Session],
    clip_ids: Sequence[str],
    *,
    places: Sequence[str] | None = None,
) -> IndexSnapshot:
    """Return a snapshot that holds every clip of ``clip_ids``, or say why one cannot be searched.

    The clips absent from the current snapshot are read from the database in one query; the
    first of them (in the order given) that is unknown or not ready decides the answer.

    Parameters
    ----------
    index : SearchIndex
        The replica's index.
    session_factory : sessionmaker
        Opens sessions on the service database.
    clip_ids : sequence of str
        The query clips.
    places : sequence of str, optional
        Where each id is in the request (``"positive[2]"``), to begin its messages with.

    Raises
    ------
    NotFound
        When no live clip has one of the ids.
    Conflict
        When one exists but is not ``ready``, or is ready without a vector of the descriptor
        searches use now.
    """
    snapshot = index.current()
    absent = [c for c in clip_ids if c not in snapshot]
    if not absent:
        return snapshot
    prefixes = [f"{p}: " for p in places] if places else [""] * len(clip_ids)
    where = dict(zip(clip_ids, prefixes, strict=True))
    with session_factory() as session, session.begin():
        found = ClipRepository(session).get_many_by_public_id(absent)
        states = {c: (clip.status, clip.error) for c, clip in found.items()}
    for clip_id in absent:
        if clip_id not in states:
            raise NotFound(f"{where[clip_id]}no clip {shown(clip_id)}")
        status, error = states[clip_id]
        if status != ClipStatus.READY:
            hint = (
                f": {error}"
                if status == ClipStatus.FAILED and error
                else "; retry once it is ready"
            )
            raise Conflict(f"{where[clip_id]}clip {shown(clip_id)} is {status}, not ready{hint}")
    snapshot = index.current()  # they became ready after the snapshot was taken
    for clip_id in absent:
        if clip_id not in snapshot:
            raise Conflict(
                f"{where[clip_id]}clip {shown(clip_id)} is ready but has no "
                f"{snapshot.descriptor} vector, the descriptor search uses now (a reindex has not "
                "reached it, or failed on it: see the clip's error); retry later"
            )
    return snapshot


MAX_NAME_CANDIDATES = 10
"""Most clips a 422 for an ambiguous ``clip_name`` lists."""


def clip_id_of_name(session_factory: sessionmaker[Session], name: str) -> str:
    """Return the public id of the one live clip named ``name``.

    Raises
    ------
    NotFound
        When no live clip has the name.
    UnprocessableEntity
        When several have it; the message lists the first :data:`MAX_NAME_CANDIDATES` (id,
        status and label) and how many there are.
    """
    with session_factory() as session, session.begin():
        clips, n_named = ClipRepository(session).live_named(name, limit=MAX_NAME_CANDIDATES)
        listed = [(c.public_id, c.status, c.label) for c in clips]
    if n_named == 0:
        raise NotFound(f"no live clip is named {shown(name)}")
    if n_named == 1:
        return listed[0][0]
    shown_ids = ", ".join(
        f"{pid} ({status}{f', label {shown(label)}' if label else ''})"
        for pid, status, label in listed
    )
    more = f", and {n_named - len(listed)} more" if n_named > len(listed) else ""
    raise UnprocessableEntity(
        f"clip_name {shown(name)} names {n_named} live clips: {shown_ids}{more}; search by "
        "clip_id, or rename them apart"
    )


def search_by_examples(
    index: SearchIndex, session_factory: sessionmaker[Session], request: SearchIn
) -> SearchOut:
    """More like these: the clips nearest to the Rocchio combination of example clips.

    The ``positive`` (and ``negative``) clips are read from the index of the answer's metric
    (their learned embeddings, or their scaled vectors for ``euclidean``) and combined by
    :func:`kinemetric.rocchio.combine_examples` with ``negative_weight``; with ``exclude_self``
    none of them is returned.

    Raises
    ------
    NotFound
        When no live clip has one of the ids (the message names it and its position).
    Conflict
        When one is not ``ready`` or not indexed under the descriptor searches use now.
    UnprocessableEntity
        When the combined query is not finite in float32 (a huge ``negative_weight`` on far
        apart examples).
    """
    positive = list(request.positive or ())
    negative = list(request.negative or ())
    places = [f"positive[{i}]" for i in range(len(positive))]
    places += [f"negative[{i}]" for i in range(len(negative))]
    snapshot = searchable_snapshot(index, session_factory, positive + negative, places=places)
    metric = effective_metric(snapshot, request.metric)
    vectors = snapshot.index_for(metric)
    pos = np.stack([_indexed(vectors.vector(c), c) for c in positive])  # (n_positive, dim)
    neg = np.stack([_indexed(vectors.vector(c), c) for c in negative]) if negative else None
    query = combine_examples(pos, neg, negative_weight=request.negative_weight)
    problem = row_problem(query)
    if problem is not None:
        raise UnprocessableEntity(
            f"the combined query cannot be searched ({problem}); lower negative_weight"
        )
    return _answer(
        snapshot,
        metric,
        query.astype(np.float32),
        k=request.k,
        label=request.label,
        exclude={*positive, *negative} if request.exclude_self else None,
        query=SearchQuery(positive=positive, negative=negative or None),
    )


def _indexed(vector: np.ndarray | None, clip_id: str) -> np.ndarray:
    if vector is None:  # pragma: no cover - names and indexes are built from the same rows
        raise Conflict(f"clip {shown(clip_id)} is not indexed; retry")
    return vector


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
    )
