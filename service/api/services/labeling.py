"""Use cases of labeling: suggestions on clips, the "to label" queue, batch labels, who labeled.

Suggestions come from :class:`service.core.suggestions.Suggester` over the search index's current
snapshot (computed once per catalog version). A label batch is applied in one transaction, all
items or none, and records ``label_source``, ``labeled_by`` and ``labeled_at`` like ``PATCH``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

from fastapi import Request
from sqlalchemy.orm import Session

from service.api.auth import API_KEY_HEADER
from service.api.errors import NotFound, UnprocessableEntity
from service.api.inputs import has_control_characters, shown
from service.api.schemas import MAX_TEXT, ClipLabelBatch, ClipLabelResult, ClipOut, ToLabelOut
from service.api.state import state_of
from service.core.db.base import is_public_id, utcnow
from service.core.db.enums import ClipStatus, LabelSource
from service.core.db.queue import begin_write
from service.core.db.repositories import CatalogRepository, ClipRepository
from service.core.suggestions import MAX_QUEUE, Suggester, SuggestionSet

__all__ = [
    "USER_HEADER",
    "check_ids",
    "current_suggestions",
    "label_clips",
    "labeled_by",
    "to_label",
]

log = logging.getLogger(__name__)

USER_HEADER = "X-Kinemetric-User"
"""Header naming the person behind a label change (recorded as ``labeled_by``)."""


def current_suggestions(request: Request) -> SuggestionSet | None:
    """Return the suggestions of the search index's current snapshot, or None.

    The cache lives on ``app.state`` beside the app's other objects (created on first use). A
    snapshot that cannot be built (no model file, an empty library) gives None: a clip is then
    shown without a suggestion rather than failing its read.
    """
    state = state_of(request)
    suggester = getattr(state, "suggester", None)
    if suggester is None:
        suggester = state.suggester = Suggester()
    try:
        return suggester.for_snapshot(state.index.current())
    except Exception:  # suggestions are an aid: never the reason a clip cannot be read
        log.exception("label suggestions are unavailable")
        return None


def labeled_by(request: Request) -> str | None:
    """Who makes a label change: the ``X-Kinemetric-User`` header, else ``api-key:<n>``.

    ``<n>`` is the position (from 1) of the request's key among the configured API keys, so the
    key itself is never stored. None when the API is open and no header is sent.

    Raises
    ------
    UnprocessableEntity
        For a header that is blank, longer than 255 characters or holds a control character.
    """
    raw = request.headers.get(USER_HEADER)
    if raw is not None:
        value = raw.strip()
        if not value or len(value) > MAX_TEXT or has_control_characters(value):
            raise UnprocessableEntity(
                f"the {USER_HEADER} header must hold 1 to {MAX_TEXT} printable characters"
            )
        return value
    keys = state_of(request).settings.api_keys
    given = request.headers.get(API_KEY_HEADER)
    if keys and given is not None and given in keys:
        return f"api-key:{keys.index(given) + 1}"
    return None


def check_ids(batch: ClipLabelBatch) -> None:
    """Refuse a batch naming an id that cannot be a clip's, before the database is read.

    Raises
    ------
    NotFound
        Naming the first such id; nothing is changed.
    """
    for item in batch.items:
        if not is_public_id(item.id, "c"):
            raise NotFound(f"no clip {shown(item.id)}: no label was changed")


def label_clips(
    session: Session,
    batch: ClipLabelBatch,
    *,
    suggestions: SuggestionSet | None,
    who: str | None,
) -> ClipLabelResult:
    """Apply every label of ``batch`` in one transaction, or none of them.

    Any live clip may be labeled, whatever its status (as with ``PATCH``): the label feeds
    training once the clip is ready. An item equal to the clip's current suggestion is recorded
    as ``accepted_suggestion``, any other as ``human``; an item equal to the clip's label
    changes nothing.

    Raises
    ------
    NotFound
        Naming the first id (in request order) that is no live clip; nothing is changed.
    """
    ids = [item.id for item in batch.items]
    with begin_write(session):
        repo = ClipRepository(session)
        clips = repo.get_many_by_public_id(ids)
        missing = [cid for cid in ids if cid not in clips]
        if missing:
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            raise NotFound(f"no clip {shown(missing[0])}{more}: no label was changed")
        now = utcnow()
        n_changed = n_accepted = 0
        bump = False
        for item in batch.items:
            clip = clips[item.id]
            hint = None if suggestions is None else suggestions.get(item.id)
            accepted = hint is not None and clip.label is None and hint.label == item.label
            source = LabelSource.ACCEPTED_SUGGESTION if accepted else LabelSource.HUMAN
            change = repo.update(
                clip, now=now, label=item.label, label_source=source, labeled_by=who
            )
            if change.label_changed:
                n_changed += 1
                n_accepted += int(accepted)
                bump |= clip.status == ClipStatus.READY
        if bump:
            CatalogRepository(session).bump(now=now)
        session.flush()
        items = [ClipOut.from_row(clips[cid]) for cid in ids]
    log.info(
        "label batch: %d clips, %d changed (%d accepted suggestions)",
        len(ids),
        n_changed,
        n_accepted,
    )
    return ClipLabelResult(items=items, n_changed=n_changed, n_accepted_suggestions=n_accepted)


def to_label(session: Session, suggestions: SuggestionSet | None, n: int) -> ToLabelOut:
    """Return the first ``n`` clips of the "to label" queue, with their suggestions.

    Clips that left or got a label since the snapshot are skipped (the next snapshot drops them).
    """
    if suggestions is None:
        return ToLabelOut(items=[], n_unlabeled=0, model_version=None)
    wanted: Sequence[str] = suggestions.queue[: min(n, MAX_QUEUE)]
    with session.begin():
        rows = ClipRepository(session).get_many_by_public_id(list(wanted))
        items = [
            ClipOut.from_row(rows[cid], suggestion=suggestions.get(cid))
            for cid in wanted
            if cid in rows and rows[cid].label is None and rows[cid].status == ClipStatus.READY
        ]
    return ToLabelOut(
        items=items, n_unlabeled=suggestions.n_unlabeled, model_version=suggestions.model_version
    )
