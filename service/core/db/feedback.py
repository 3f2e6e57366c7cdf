"""Queries on the relevance-feedback pairs (``feedback_pair``, METHOD.md sec 5.7).

A pair is unordered: :func:`normalise` orders its two clip ids, and the table holds at most one
judgement per pair, so :meth:`FeedbackRepository.record` is an upsert whose outcome says whether
the judgement was new, replaced a contradicting one, or was already there.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Literal

from sqlalchemy import delete, func, or_, select
from sqlalchemy.orm import Session

from service.core.db.base import is_public_id
from service.core.db.models import FeedbackPair

__all__ = ["FeedbackRepository", "Outcome", "TrainingPair", "normalise", "pair_indices"]

Outcome = Literal["created", "replaced", "unchanged"]


def normalise(a: int, b: int) -> tuple[int, int]:
    """Return the two clip ids of an unordered pair, smaller first.

    Raises
    ------
    ValueError
        When ``a == b`` (a clip is not paired with itself).
    """
    if a == b:
        raise ValueError(f"clip {a} cannot be paired with itself")
    return (a, b) if a < b else (b, a)


@dataclass(frozen=True)
class TrainingPair:
    """A stored pair as a train job reads it: the two clips' internal ids and the kind."""

    clip_lo_id: int
    clip_hi_id: int
    relevant: bool


class FeedbackRepository:
    """Queries on feedback pairs; never commits (the use case does).

    Parameters
    ----------
    session : Session
    """

    def __init__(self, session: Session) -> None:
        self.session = session

    def record(
        self,
        *,
        query_clip_id: int,
        clip_id: int,
        relevant: bool,
        model_version: int | None,
        principal: str,
        now: datetime,
    ) -> tuple[FeedbackPair, Outcome]:
        """Store one judgement of the pair (query, clip): the newest judgement of a pair wins.

        Returns
        -------
        pair : FeedbackPair
        outcome : {"created", "replaced", "unchanged"}
            ``"unchanged"`` when the pair was stored with the same ``relevant`` (a repeat is
            idempotent: nothing is written); ``"replaced"`` when it was stored with the other
            one, which this judgement replaces (who, when, model version and query included).
        """
        lo, hi = normalise(query_clip_id, clip_id)
        row = self.session.scalars(
            select(FeedbackPair).where(FeedbackPair.clip_lo_id == lo, FeedbackPair.clip_hi_id == hi)
        ).one_or_none()
        if row is None:
            row = FeedbackPair(
                clip_lo_id=lo,
                clip_hi_id=hi,
                query_clip_id=query_clip_id,
                relevant=relevant,
                model_version=model_version,
                principal=principal,
                created_at=now,
                updated_at=now,
            )
            self.session.add(row)
            self.session.flush()
            return row, "created"
        if row.relevant == relevant:
            return row, "unchanged"
        row.relevant, row.query_clip_id = relevant, query_clip_id
        row.model_version, row.principal, row.updated_at = model_version, principal, now
        return row, "replaced"

    def get_by_public_id(self, public_id: str) -> FeedbackPair | None:
        """Return the pair of that public id (``"f_…"``), or None."""
        if not is_public_id(public_id, "f"):
            return None
        return self.session.scalars(
            select(FeedbackPair).where(FeedbackPair.public_id == public_id)
        ).one_or_none()

    def page(
        self, *, limit: int, after_id: int | None = None, clip_id: int | None = None
    ) -> tuple[list[FeedbackPair], int | None]:
        """Return one page of pairs in the order they were first recorded.

        Parameters
        ----------
        limit : int
            Page size (>= 1).
        after_id : int, optional
            Internal id of the last pair of the previous page.
        clip_id : int, optional
            Only pairs with this clip at either end.

        Returns
        -------
        pairs : list of FeedbackPair
        next_after_id : int or None
            The ``after_id`` of the next page, None on the last page.
        """
        if limit < 1:
            raise ValueError(f"limit={limit} must be at least 1")
        stmt = select(FeedbackPair)
        if after_id is not None:
            stmt = stmt.where(FeedbackPair.id > after_id)
        if clip_id is not None:
            stmt = stmt.where(
                or_(FeedbackPair.clip_lo_id == clip_id, FeedbackPair.clip_hi_id == clip_id)
            )
        rows = list(self.session.scalars(stmt.order_by(FeedbackPair.id).limit(limit + 1)))
        if len(rows) > limit:
            return rows[:limit], rows[limit - 1].id
        return rows, None

    def delete(self, pair: FeedbackPair) -> None:
        """Remove one pair."""
        self.session.delete(pair)

    def delete_for_clip(self, clip_id: int) -> int:
        """Remove every pair of a clip (it is being deleted); return how many."""
        result = self.session.execute(
            delete(FeedbackPair).where(
                or_(FeedbackPair.clip_lo_id == clip_id, FeedbackPair.clip_hi_id == clip_id)
            )
        )
        return int(getattr(result, "rowcount", 0) or 0)

    def for_training(self) -> list[TrainingPair]:
        """Every stored pair, by id: what a train job maps onto its snapshot."""
        rows = self.session.execute(
            select(
                FeedbackPair.clip_lo_id, FeedbackPair.clip_hi_id, FeedbackPair.relevant
            ).order_by(FeedbackPair.id)
        )
        return [TrainingPair(int(lo), int(hi), bool(rel)) for lo, hi, rel in rows]

    def changes(self, *, since: datetime | None) -> tuple[int, datetime | None]:
        """Count the pairs judged (created or replaced) after ``since``; the newest such time.

        What the auto-retrain policy compares with a model's snapshot (a removed pair leaves no
        trace, so a removal alone does not count).
        """
        stmt = select(func.count(), func.max(FeedbackPair.updated_at))
        if since is not None:
            stmt = stmt.where(FeedbackPair.updated_at > since)
        n, newest = self.session.execute(stmt).one()
        return int(n or 0), newest

    def count(self) -> int:
        """Return the number of stored pairs."""
        return int(self.session.scalar(select(func.count()).select_from(FeedbackPair)) or 0)


def pair_indices(
    pairs: Sequence[TrainingPair], row_of: dict[int, int]
) -> tuple[list[tuple[int, int]], list[tuple[int, int]], int]:
    """Map stored pairs onto the rows of a training snapshot.

    Parameters
    ----------
    pairs : sequence of TrainingPair
    row_of : dict of int to int
        Row of each snapshot clip, by internal clip id.

    Returns
    -------
    must_link, cannot_link : list of (int, int)
        Row pairs of the pairs whose two clips are in the snapshot.
    skipped : int
        Pairs with a clip outside the snapshot (not ready, deleted, no vector of the
        descriptor, or left out for unusable features).
    """
    must: list[tuple[int, int]] = []
    cannot: list[tuple[int, int]] = []
    skipped = 0
    for p in pairs:
        i, j = row_of.get(p.clip_lo_id), row_of.get(p.clip_hi_id)
        if i is None or j is None:
            skipped += 1
            continue
        (must if p.relevant else cannot).append((i, j))
    return must, cannot, skipped
