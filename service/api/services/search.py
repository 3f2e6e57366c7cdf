"""Use cases of search: k-NN by a stored clip, or by an uploaded file embedded on the fly.

Both take one :class:`~service.core.index.IndexSnapshot` at the start and compute the whole answer
from it, so the ``model_version`` an answer names is the one that produced every distance in it,
whatever model switch happens meanwhile.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from kinemetric.pipeline import ClipFeatures
from kinemetric.rocchio import combine_examples
from service.api.errors import (
    Conflict,
    NotFound,
    PayloadTooLarge,
    ServiceError,
    UnprocessableEntity,
)
from service.api.inputs import shown
from service.api.schemas import (
    MAX_K,
    MAX_SEARCH_WINDOW,
    SearchBatchIn,
    SearchBatchOut,
    SearchFilter,
    SearchHit,
    SearchIn,
    SearchOut,
    SearchQuery,
)
from service.api.services.clips import ClipUpload
from service.api.services.explain import explain_hits
from service.api.services.filters import check_known_labels
from service.core.db.enums import ClipStatus
from service.core.db.repositories import ClipRepository
from service.core.filters import ClipFilter
from service.core.index import IndexSnapshot, SearchIndex, row_problem

__all__ = [
    "MAX_NAME_CANDIDATES",
    "check_k",
    "clip_id_of_name",
    "effective_metric",
    "out_of_memory_message",
    "search_batch",
    "search_by_clip",
    "search_by_upload",
    "searchable_snapshot",
    "upload_features",
]

_CURSOR_VERSION = 1


def effective_metric(snapshot: IndexSnapshot, requested: str) -> str:
    """Return the metric an answer uses: ``learned`` falls back to ``euclidean`` without model."""
    if requested == "learned" and snapshot.model is None:
        return "euclidean"
    return requested


@dataclass(frozen=True)
class _Plan:
    """One query resolved against a snapshot: what to rank, under which filter, from where."""

    metric: str
    vector: np.ndarray
    k: int
    offset: int
    where: ClipFilter | None
    exclude: frozenset[str] | None
    query: SearchQuery
    fingerprint: str
    explain_top: int | None = None
    """Explain each hit with this many feature groups (``explain``); None: no explanation."""
    query_vector: np.ndarray | None = None
    """The raw query vector of an uploaded file (a stored query clip's is read to explain)."""
    examples: tuple[tuple[str, ...], tuple[str, ...], float] | None = None
    """More like these: the positive and negative clips and ``negative_weight``."""


def _fingerprint(identity: dict[str, Any]) -> str:
    """Hash what makes two page requests the same query (not ``k``, not the page)."""
    text = json.dumps(identity, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def _encode_cursor(fingerprint: str, model_version: int | None, offset: int) -> str:
    raw = json.dumps(
        {"v": _CURSOR_VERSION, "q": fingerprint, "m": model_version, "o": offset},
        separators=(",", ":"),
    ).encode("ascii")
    return base64.urlsafe_b64encode(raw).decode("ascii").rstrip("=")


def _decode_cursor(cursor: str, fingerprint: str, model_version: int | None) -> int:
    """Return the offset a cursor holds, after checking it belongs to this query and model.

    Raises
    ------
    UnprocessableEntity
        When the cursor was not made by this server, or for another query.
    Conflict
        When the model changed since the cursor's page (the ranking is another one).
    """
    try:
        data = json.loads(base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)))
    except (binascii.Error, UnicodeDecodeError, ValueError):
        data = None
    valid = (
        isinstance(data, dict)
        and data.get("v") == _CURSOR_VERSION
        and isinstance(data.get("q"), str)
        and (data.get("m") is None or type(data.get("m")) is int)
        and type(data.get("o")) is int
        and 0 <= data["o"] < MAX_SEARCH_WINDOW
    )
    if not valid:
        raise UnprocessableEntity("cursor is not valid: pass the next_cursor of a previous page")
    if data["q"] != fingerprint:
        raise UnprocessableEntity(
            "cursor was made for another query (clip, metric, label, filter or exclude_self "
            "differ): send it with the query of its page"
        )
    if data["m"] != model_version:
        raise Conflict(
            f"the model changed since the previous page (model {data['m']}, now "
            f"{model_version}): the ranking is another one; start again without a cursor"
        )
    return int(data["o"])


def check_window(k: int, offset: int) -> None:
    """Refuse a page that reaches past rank ``MAX_SEARCH_WINDOW`` with a 422 naming the cap."""
    if offset + k > MAX_SEARCH_WINDOW:
        raise UnprocessableEntity(
            f"offset + k must be at most {MAX_SEARCH_WINDOW:,} (the paging window), got "
            f"{offset} + {k} = {offset + k}"
        )


def _resolve_filter(snapshot: IndexSnapshot, flt: SearchFilter | None) -> ClipFilter | None:
    """Return the core filter of a request, its labels checked against the snapshot's."""
    if flt is None:
        return None
    core = flt.to_core()
    if core.labels is not None:
        check_known_labels(flt.labels or [], snapshot.meta.label_vocab, "filter.labels")
    return None if core.is_empty else core


def _plan(
    snapshot: IndexSnapshot,
    *,
    metric: str,
    vector: np.ndarray,
    k: int,
    offset: int,
    cursor: str | None,
    label: str | None,
    flt: SearchFilter | None,
    exclude: frozenset[str] | None,
    query: SearchQuery,
    identity: dict[str, Any],
    explain_top: int | None = None,
    query_vector: np.ndarray | None = None,
    examples: tuple[tuple[str, ...], tuple[str, ...], float] | None = None,
) -> _Plan:
    where = _resolve_filter(snapshot, flt)
    if label is not None:  # the v1 filter: ANDed, and an unknown label matches nothing
        where = (where or ClipFilter()).with_label(label)
    fingerprint = _fingerprint(
        {
            **identity,
            "label": label,
            "filter": None if flt is None else flt.model_dump(mode="json", exclude_none=True),
        }
    )
    if cursor is not None:
        offset = _decode_cursor(cursor, fingerprint, snapshot.model_version)
    check_window(k, offset)
    return _Plan(
        metric,
        vector,
        k,
        offset,
        where,
        exclude,
        query,
        fingerprint,
        explain_top=explain_top,
        query_vector=query_vector,
        examples=examples,
    )


def _explain(snapshot: IndexSnapshot, plan: _Plan, hits: list[SearchHit]) -> None:
    """Set each hit's ``explain`` from its raw vector and the query's (with ``explain_top``).

    The raw query of examples is their Rocchio combination in the raw space, which the linear
    embedding maps exactly onto the combined query that was ranked; a hit (or an example) whose
    vector is gone since the snapshot is left unexplained.
    """
    if plan.explain_top is None:
        return
    query_vector = plan.query_vector
    if plan.examples is not None:
        positive, negative, weight = plan.examples
        raw = snapshot.raw_vectors([*positive, *negative])
        if all(c in raw for c in (*positive, *negative)):
            query_vector = combine_examples(
                np.stack([raw[c] for c in positive]),
                np.stack([raw[c] for c in negative]) if negative else None,
                negative_weight=weight,
            )
    why = explain_hits(
        snapshot,
        plan.metric,
        [h.clip_id for h in hits],
        top=plan.explain_top,
        query_vector=query_vector,
        query_clip=None if plan.examples is not None else plan.query.clip_id,
    )
    for hit, groups in zip(hits, why, strict=True):
        hit.explain = groups  # the hits are this answer's own


def _out(snapshot: IndexSnapshot, plan: _Plan, ids: np.ndarray, distances: np.ndarray) -> SearchOut:
    hits = [
        SearchHit(
            clip_id=str(cid),
            distance=float(dist),
            label=snapshot.labels.get(str(cid)),
            name=snapshot.names.get(str(cid), ""),
        )
        for cid, dist in zip(ids, distances, strict=True)
    ]
    _explain(snapshot, plan, hits)
    next_offset = plan.offset + plan.k
    full = len(hits) == plan.k and next_offset < MAX_SEARCH_WINDOW
    return SearchOut(
        model_version=snapshot.model_version,
        descriptor=snapshot.descriptor,
        metric=plan.metric,  # type: ignore[arg-type]
        query=plan.query,
        results=hits,
        offset=plan.offset,
        next_cursor=(
            _encode_cursor(plan.fingerprint, snapshot.model_version, next_offset) if full else None
        ),
    )


def _answer(snapshot: IndexSnapshot, plan: _Plan) -> SearchOut:
    ids, distances = snapshot.index_for(plan.metric).search(
        plan.vector, plan.k, exclude=plan.exclude, where=plan.where, offset=plan.offset
    )
    return _out(snapshot, plan, ids, distances)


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
    where: dict[str, str] = {}
    for clip_id, prefix in zip(clip_ids, prefixes, strict=True):
        where.setdefault(clip_id, prefix)  # a clip named twice: its first place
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


def _indexed(vector: np.ndarray | None, clip_id: str) -> np.ndarray:
    if vector is None:  # pragma: no cover - names and indexes are built from the same rows
        raise Conflict(f"clip {shown(clip_id)} is not indexed; retry")
    return vector


def _query_clips(
    request: SearchIn, clip_id: str | None, where: str = ""
) -> tuple[list[str], list[str]]:
    """Return the stored clips a request's query needs, and where each is in the request."""
    if request.positive is not None:
        positive, negative = list(request.positive), list(request.negative or ())
        places = [f"{where}positive[{i}]" for i in range(len(positive))]
        places += [f"{where}negative[{i}]" for i in range(len(negative))]
        return positive + negative, places
    return [str(clip_id)], [where.removesuffix(".")]


def _request_plan(snapshot: IndexSnapshot, request: SearchIn, clip_id: str | None) -> _Plan:
    """Plan a search by a stored clip (``clip_id``, resolved from ``clip_name``) or examples.

    More like these: the ``positive`` (and ``negative``) clips are read from the index of the
    answer's metric (their learned embeddings, or their scaled vectors for ``euclidean``) and
    combined by :func:`kinemetric.rocchio.combine_examples` with ``negative_weight``; with
    ``exclude_self`` none of them is returned.

    Raises
    ------
    UnprocessableEntity
        When the combined query is not finite in float32 (a huge ``negative_weight`` on far
        apart examples), or the filter or page is bad (:func:`_plan`).
    """
    metric = effective_metric(snapshot, request.metric)
    vectors = snapshot.index_for(metric)
    identity: dict[str, Any] = {"metric": request.metric, "exclude_self": request.exclude_self}
    if request.positive is not None:
        positive, negative = list(request.positive), list(request.negative or ())
        pos = np.stack([_indexed(vectors.vector(c), c) for c in positive])  # (n_positive, dim)
        neg = np.stack([_indexed(vectors.vector(c), c) for c in negative]) if negative else None
        combined = combine_examples(pos, neg, negative_weight=request.negative_weight)
        problem = row_problem(combined)
        if problem is not None:
            raise UnprocessableEntity(
                f"the combined query cannot be searched ({problem}); lower negative_weight"
            )
        vector = combined.astype(np.float32)
        exclude = frozenset({*positive, *negative}) if request.exclude_self else None
        query = SearchQuery(positive=positive, negative=negative or None)
        identity |= {
            "positive": positive,
            "negative": negative,
            "negative_weight": request.negative_weight if negative else None,
        }
    else:
        cid = str(clip_id)
        vector = _indexed(vectors.vector(cid), cid)
        exclude = frozenset({cid}) if request.exclude_self else None
        query = SearchQuery(clip_id=cid, clip_name=request.clip_name)
        identity["clip_id"] = cid
    return _plan(
        snapshot,
        metric=metric,
        vector=vector,
        k=request.k,
        offset=request.offset,
        cursor=request.cursor,
        label=request.label,
        flt=request.filter,
        exclude=exclude,
        query=query,
        identity=identity,
        explain_top=request.explain_top if request.explain else None,
        examples=(
            (tuple(request.positive), tuple(request.negative or ()), request.negative_weight)
            if request.positive is not None
            else None
        ),
    )


def _query_clip_id(session_factory: sessionmaker[Session], request: SearchIn) -> str | None:
    """Return the request's query clip id (``clip_name`` resolved), None for examples."""
    if request.clip_name is not None:
        return clip_id_of_name(session_factory, request.clip_name)
    return request.clip_id


def search_by_clip(
    index: SearchIndex, session_factory: sessionmaker[Session], request: SearchIn
) -> SearchOut:
    """Find the clips nearest to a stored, ready clip, or to examples (more like these).

    Raises
    ------
    NotFound
        When no live clip has the id (or the name, or an example's id: named with its place).
    Conflict
        When a query clip exists but is not ``ready`` (queued, processing or failed), or the
        request's cursor was made under another model.
    UnprocessableEntity
        When several live clips have the name, the filter names a label no searchable clip
        has, or the page is past the window.
    """
    clip_id = _query_clip_id(session_factory, request)
    ids, places = _query_clips(request, clip_id)
    snapshot = searchable_snapshot(
        index, session_factory, ids, places=places if request.positive is not None else None
    )
    return _answer(snapshot, _request_plan(snapshot, request, clip_id))


def search_batch(
    index: SearchIndex, session_factory: sessionmaker[Session], request: SearchBatchIn
) -> SearchBatchOut:
    """Answer several searches under one snapshot, in one pass per metric and filter.

    Queries with the same metric and filter are ranked together by matrix-matrix products over
    the matching columns (:meth:`service.core.index.ExactIndex.search_many`); each answer equals
    the one ``POST /v1/search`` gives for the same query and snapshot.

    Raises
    ------
    NotFound, Conflict, UnprocessableEntity
        What the first failing query would raise alone, its message starting with its
        position: ``"queries[3]: no clip 'c_…'"``. Nothing is answered then.
    """
    clip_ids: list[str | None] = []
    for pos, query in enumerate(request.queries):
        try:
            clip_ids.append(_query_clip_id(session_factory, query))
        except ServiceError as exc:
            raise type(exc)(f"queries[{pos}]: {exc.detail}") from None
    needed: list[str] = []
    places: list[str] = []
    for pos, (query, clip_id) in enumerate(zip(request.queries, clip_ids, strict=True)):
        query_clips, query_places = _query_clips(query, clip_id, f"queries[{pos}].")
        needed += query_clips
        places += query_places
    snapshot = searchable_snapshot(index, session_factory, needed, places=places)
    plans: list[_Plan] = []
    for pos, (query, clip_id) in enumerate(zip(request.queries, clip_ids, strict=True)):
        try:
            plans.append(_request_plan(snapshot, query, clip_id))
        except ServiceError as exc:
            raise type(exc)(f"queries[{pos}]: {exc.detail}") from None
    groups: dict[tuple[str, ClipFilter | None], list[int]] = {}
    for pos, plan in enumerate(plans):
        groups.setdefault((plan.metric, plan.where), []).append(pos)
    answers: list[SearchOut | None] = [None] * len(plans)
    for (metric, where), members in groups.items():
        found = snapshot.index_for(metric).search_many(
            np.stack([plans[i].vector for i in members]),
            [plans[i].k for i in members],
            where=where,
            excludes=[plans[i].exclude for i in members],
            offsets=[plans[i].offset for i in members],
        )
        for i, (ids, distances) in zip(members, found, strict=True):
            answers[i] = _out(snapshot, plans[i], ids, distances)
    return SearchBatchOut(
        model_version=snapshot.model_version,
        descriptor=snapshot.descriptor,
        answers=[a for a in answers if a is not None],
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


def upload_features(
    snapshot: IndexSnapshot, upload: ClipUpload, *, max_frames: int | None
) -> ClipFeatures:
    """Compute an uploaded query's features for the descriptor of ``snapshot`` (no sketch).

    Raises
    ------
    kinemetric.errors.ClipTooLongError, kinemetric.errors.MotionParseError
        When the clip is too long or does not parse.
    PayloadTooLarge
        When computing its features runs out of memory.
    Conflict
        When search uses a descriptor this version of the library cannot compute.
    """
    from kinemetric.pipeline import extract_features
    from service.core.features import feature_config

    try:
        config = feature_config(snapshot.descriptor, max_frames=max_frames)
    except ValueError as exc:
        raise Conflict(
            f"search uses descriptor {snapshot.descriptor}, which this version cannot compute "
            f"for an uploaded file ({exc}); search by a stored clip, or reindex and retrain"
        ) from exc
    try:
        return extract_features(
            upload.data,
            format=upload.format,
            skeleton=upload.skeleton,
            name=upload.name,
            config=config,
            with_sketch=False,  # a query is never stored: its sketch would go unused
        )
    except MemoryError:
        pass  # answered below, once the failed attempt's arrays are freed
    raise PayloadTooLarge(out_of_memory_message(upload))


def search_by_upload(
    index: SearchIndex,
    upload: ClipUpload,
    *,
    k: int,
    metric: str,
    label: str | None,
    max_frames: int | None = None,
    flt: SearchFilter | None = None,
    offset: int = 0,
    cursor: str | None = None,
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
    flt : SearchFilter, optional
        Only clips meeting it.
    offset : int, default=0
        Ranks skipped (the page).
    cursor : str, optional
        ``next_cursor`` of the previous page of the same file and fields (instead of
        ``offset``).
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
    snapshot = index.current()
    features = upload_features(snapshot, upload, max_frames=max_frames)
    used = effective_metric(snapshot, metric)
    with np.errstate(over="ignore", invalid="ignore"):  # checked just below
        vector = snapshot.embed(features.vector, used)
    problem = row_problem(features.vector) or row_problem(vector)
    if problem is not None:
        raise UnprocessableEntity(
            f"{upload.name}: the motion's features cannot be searched ({problem}); the file "
            "most likely holds an absurd coordinate"
        )
    plan = _plan(
        snapshot,
        metric=used,
        vector=vector,
        k=k,
        offset=offset,
        cursor=cursor,
        label=label,
        flt=flt,
        exclude=None,
        query=SearchQuery(name=upload.name),
        identity={
            "upload_sha256": hashlib.sha256(upload.data).hexdigest(),
            "skeleton_sha256": (
                None if upload.skeleton is None else hashlib.sha256(upload.skeleton).hexdigest()
            ),
            "metric": metric,
        },
        explain_top=explain_top,
        query_vector=features.vector,
    )
    return _answer(snapshot, plan)
