"""``/v1/labels``: every label of the library with its clip counts, for pickers and filters."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.deps import SessionDep
from service.api.schemas import LabelCount, LabelItems
from service.core.db.repositories import ClipRepository

__all__ = ["router"]

router = APIRouter(prefix="/labels", tags=["clips"])


@router.get("", summary="List the labels")
def list_labels(session: SessionDep) -> LabelItems:
    """Return every label of the live clips, sorted, with how many clips carry it.

    `n_clips` counts every live clip with the label whatever its status; `n_ready` the ready
    ones (what search filters by `label` can return and what training uses).
    """
    with session.begin():
        rows = ClipRepository(session).label_summary()
    return LabelItems(
        items=[LabelCount(label=lab, n_clips=n, n_ready=ready) for lab, n, ready in rows]
    )
