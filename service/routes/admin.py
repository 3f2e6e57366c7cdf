"""``/v1/admin``: training and model activation, behind the admin bearer token."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Depends, Path

from service.deps import SessionDep, SettingsDep, require_admin
from service.inputs import AsciiInt
from service.schemas import ModelOut, RetrainIn, RetrainOut
from service.services import training

__all__ = ["router"]

_AUTH = {401: {"description": "Missing or wrong admin token."}}

router = APIRouter(
    prefix="/admin", tags=["admin"], dependencies=[Depends(require_admin)], responses=_AUTH
)


@router.post(
    "/retrain",
    status_code=202,
    summary="Train a new model",
    responses={
        409: {"description": "A training job is already queued or running."},
        422: {"description": "Bad params, or too few labeled clips (says how many are needed)."},
    },
)
def retrain(
    session: SessionDep,
    settings: SettingsDep,
    body: Annotated[RetrainIn | None, Body()] = None,
) -> RetrainOut:
    """Queue a training job on every ready clip (labeled and unlabeled).

    The job runs model selection (a small grid of the residual weights, scored by validation
    R-precision on held-back labeled clips against the Euclidean baseline), writes model
    `model_version`, and activates it according to `activate`. Follow it with
    `GET /v1/jobs/{job_id}`.
    """
    return training.request_retrain(session, settings, body or RetrainIn())


@router.post(
    "/models/{version}/activate",
    summary="Activate a model (rollback)",
    responses={404: {"description": "No such model."}, 409: {"description": "Not ready."}},
)
def activate(
    version: Annotated[AsciiInt, Path(ge=1, le=2**31 - 1)], session: SessionDep
) -> ModelOut:
    """Make model `version` the active one; searches switch to it atomically."""
    return training.activate_model(session, version)
