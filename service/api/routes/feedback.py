"""``/v1/feedback``: relevance judgements on search answers (must-link / cannot-link pairs)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from service.api.auth import principal_of
from service.api.deps import SessionDep
from service.api.inputs import AsciiInt
from service.api.schemas import FeedbackIn, FeedbackOut, FeedbackPostOut, Page
from service.api.services import feedback
from service.api.state import state_of

__all__ = ["router"]

router = APIRouter(prefix="/feedback", tags=["feedback"])


@router.post(
    "",
    summary="Judge the hits of a search answer",
    responses={
        404: {"description": "The query clip or a hit is unknown or deleted (named)."},
        409: {"description": "A concurrent call kept writing the same pairs; send it again."},
        413: {"description": "A body larger than KINEMETRIC_MAX_JSON_BYTES."},
        422: {
            "description": "Bad body: no items or more than 200, a hit that is the query clip, "
            "one clip marked both ways in one call, an unknown model_version, control "
            "characters or over-long ids."
        },
    },
)
def post_feedback(body: FeedbackIn, request: Request, session: SessionDep) -> FeedbackPostOut:
    """Store each judged hit as a pair with the query clip; the next training uses them.

    `relevant: true` gives a must-link pair, `false` a cannot-link pair (METHOD.md sec 5.7).

    The query must be a stored clip (`POST /v1/search`; an uploaded query has none). A pair is
    unordered and judged once: a repeat is `unchanged`, the opposite judgement of a stored pair
    `replaced` (the newest wins, whoever made either). All items are stored or none.
    """
    state = state_of(request)
    who = principal_of(request, state.settings.api_keys, state.admin_token)
    return feedback.record_feedback(session, body, who)


@router.get(
    "",
    summary="List feedback pairs",
    responses={404: {"description": "`clip_id` names no live clip."}},
)
def read_feedback(
    session: SessionDep,
    clip_id: Annotated[
        str | None, Query(max_length=64, description="Only pairs with this clip at either end.")
    ] = None,
    limit: Annotated[AsciiInt, Query(ge=1, le=1000, description="Page size.")] = 100,
    cursor: Annotated[str | None, Query(description="`next_cursor` of the previous page.")] = None,
) -> Page[FeedbackOut]:
    """Return stored pairs in the order they were first judged; follow `next_cursor`."""
    items, next_cursor = feedback.list_feedback(
        session, limit=limit, cursor=cursor, clip_id=clip_id
    )
    return Page[FeedbackOut](items=items, next_cursor=next_cursor)


@router.delete(
    "/{feedback_id}",
    status_code=204,
    summary="Remove a feedback pair",
    responses={404: {"description": "No such pair."}},
)
def remove_feedback(feedback_id: str, session: SessionDep) -> Response:
    """Remove one pair (`f_…`); trainings from now on do not use it."""
    feedback.delete_feedback(session, feedback_id)
    return Response(status_code=204)
