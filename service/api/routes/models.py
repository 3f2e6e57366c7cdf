"""``/v1/models``: trained metrics and which one is active."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.deps import SessionDep
from service.api.schemas import ModelItems, ModelOut
from service.api.services import training

__all__ = ["router"]

router = APIRouter(prefix="/models", tags=["models"])


@router.get("", summary="List models")
def read_models(session: SessionDep) -> ModelItems:
    """Return every model, newest version first, with its params and validation scores."""
    return ModelItems(items=training.list_models(session))


@router.get(
    "/active",
    summary="Get the active model",
    responses={404: {"description": "No model is active yet (search is Euclidean)."}},
)
def read_active_model(session: SessionDep) -> ModelOut:
    """Return the model `learned` searches use now."""
    return training.active_model(session)
