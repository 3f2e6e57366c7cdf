"""Use cases of relevance feedback: record judgements of search hits, list and remove them.

A judgement pairs the stored query clip of a search answer with one of its hits: relevant gives
a must-link pair, not relevant a cannot-link pair (METHOD.md sec 5.7). The table holds one
judgement per unordered pair; a newer judgement of the same two clips replaces the older one,
whoever made it (API.md, "Feedback"). Every clip named must be live: an unknown or deleted clip
is 404 naming it, and nothing of that call is stored.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.api.errors import Conflict, NotFound, UnprocessableEntity
from service.api.inputs import shown
from service.api.schemas import FeedbackIn, FeedbackOut, FeedbackPostOut, FeedbackRecorded
from service.api.services.clips import decode_cursor, encode_cursor
from service.core.db.base import utcnow
from service.core.db.feedback import FeedbackRepository
from service.core.db.models import Clip, FeedbackPair
from service.core.db.queue import begin_write
from service.core.db.repositories import ClipRepository, ModelRepository

__all__ = ["delete_feedback", "list_feedback", "record_feedback"]

log = logging.getLogger(__name__)


def _live_clip(repo: ClipRepository, clip_id: str, role: str) -> Clip:
    clip = repo.get_by_public_id(clip_id)
    if clip is not None:
        return clip
    if repo.get_by_public_id(clip_id, include_deleted=True) is not None:
        raise NotFound(f"{role} {shown(clip_id)} was deleted")
    raise NotFound(f"no clip {shown(clip_id)} ({role})")


def _out(pair: FeedbackPair, public: Mapping[int, str]) -> FeedbackOut:
    other = pair.clip_hi_id if pair.query_clip_id == pair.clip_lo_id else pair.clip_lo_id
    return FeedbackOut(
        id=pair.public_id,
        query_clip_id=public[pair.query_clip_id],
        clip_id=public[other],
        relevant=pair.relevant,
        kind="must_link" if pair.relevant else "cannot_link",
        model_version=pair.model_version,
        principal=pair.principal,
        created_at=pair.created_at,
        updated_at=pair.updated_at,
    )


def record_feedback(session: Session, body: FeedbackIn, principal: str) -> FeedbackPostOut:
    """Store the judgements of one answer, all or none, in one transaction.

    Two calls judging the same new pair at once on Postgres meet the pair's unique index: the
    loser's transaction is rolled back and run again once, when the pair exists (so it is then
    ``unchanged`` or ``replaced``, as if it had come second).

    Parameters
    ----------
    session : Session
        A fresh session.
    body : FeedbackIn
        Checked already: 1..200 items, no clip twice with opposite judgements, no item naming
        the query clip.
    principal : str
        Who judges (:func:`service.api.auth.principal_of`).

    Raises
    ------
    NotFound
        When the query clip or a hit is unknown or deleted (the message names it).
    UnprocessableEntity
        When ``model_version`` names no model.
    Conflict
        When the same pairs were still being written concurrently after the retry.
    """
    last: IntegrityError | None = None
    for attempt in (1, 2):
        try:
            return _record(session, body, principal)
        except IntegrityError as exc:
            session.rollback()
            log.info(
                "feedback on %s met a concurrent write (attempt %d)", body.query_clip_id, attempt
            )
            last = exc
    raise Conflict(
        "another call was judging the same pairs at the same moment; send the feedback again"
    ) from last


def _record(session: Session, body: FeedbackIn, principal: str) -> FeedbackPostOut:
    with begin_write(session):
        clips = ClipRepository(session)
        query = _live_clip(clips, body.query_clip_id, "query clip")
        hits = {item.clip_id: _live_clip(clips, item.clip_id, "clip") for item in body.items}
        version = body.model_version
        if version is not None and ModelRepository(session).get(version) is None:
            raise UnprocessableEntity(
                f"model_version {version} names no model (send the answer's model_version, "
                "or null for a Euclidean answer without a model)"
            )
        repo = FeedbackRepository(session)
        now = utcnow()
        public = {query.id: query.public_id, **{c.id: c.public_id for c in hits.values()}}
        done: dict[str, FeedbackRecorded] = {}
        items: list[FeedbackRecorded] = []
        for item in body.items:
            if item.clip_id in done:  # the same judgement twice in one call: a repeat
                items.append(done[item.clip_id].model_copy(update={"outcome": "unchanged"}))
                continue
            pair, outcome = repo.record(
                query_clip_id=query.id,
                clip_id=hits[item.clip_id].id,
                relevant=item.relevant,
                model_version=version,
                principal=principal,
                now=now,
            )
            session.flush()
            recorded = FeedbackRecorded(**_out(pair, public).model_dump(), outcome=outcome)
            done[item.clip_id] = recorded
            items.append(recorded)
    counts = {k: sum(i.outcome == k for i in items) for k in ("created", "replaced", "unchanged")}
    log.info(
        "feedback on %s by %s: %d created, %d replaced, %d unchanged",
        body.query_clip_id,
        principal,
        *counts.values(),
    )
    return FeedbackPostOut(items=items, **counts)


def list_feedback(
    session: Session, *, limit: int, cursor: str | None = None, clip_id: str | None = None
) -> tuple[list[FeedbackOut], str | None]:
    """Return one page of stored pairs, oldest first; ``clip_id`` keeps the pairs of one clip.

    Raises
    ------
    NotFound
        When ``clip_id`` names no live clip.
    UnprocessableEntity
        For a cursor this server did not make.
    """
    after_id = decode_cursor(cursor) if cursor else None
    with session.begin():
        clips = ClipRepository(session)
        internal = None if clip_id is None else _live_clip(clips, clip_id, "clip").id
        rows, next_after = FeedbackRepository(session).page(
            limit=limit, after_id=after_id, clip_id=internal
        )
        ids: Sequence[int] = sorted({i for r in rows for i in (r.clip_lo_id, r.clip_hi_id)})
        public = clips.public_ids_of(list(ids))
        items = [_out(r, public) for r in rows]
    return items, (encode_cursor(next_after) if next_after is not None else None)


def delete_feedback(session: Session, feedback_id: str) -> None:
    """Remove one pair; the next training no longer uses it.

    Raises
    ------
    NotFound
        When no pair has that id.
    """
    with begin_write(session):
        repo = FeedbackRepository(session)
        pair = repo.get_by_public_id(feedback_id)
        if pair is None:
            raise NotFound(f"no feedback pair {shown(feedback_id)}")
        repo.delete(pair)
    log.info("feedback pair %s deleted", feedback_id)
