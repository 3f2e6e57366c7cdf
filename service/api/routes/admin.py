"""``/v1/admin``: training, reindex, model activation and blob collection (admin token)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, Path, Query

from service.api.deps import BlobsDep, SessionDep, SettingsDep, require_admin
from service.api.inputs import AsciiInt
from service.api.schemas import (
    BlobCollectionOut,
    ModelOut,
    ReindexIn,
    ReindexOut,
    RetrainIn,
    RetrainOut,
)
from service.api.services import training
from service.core.blobgc import collect_blobs

__all__ = ["router"]

_AUTH: dict[int | str, dict[str, Any]] = {401: {"description": "Missing or wrong admin token."}}

router = APIRouter(
    prefix="/admin", tags=["admin"], dependencies=[Depends(require_admin)], responses=_AUTH
)


@router.post(
    "/retrain",
    status_code=202,
    summary="Train a new model",
    responses={
        409: {"description": "A training job is already queued or running."},
        422: {
            "description": "Bad params, an unknown descriptor, or too few labeled clips with "
            "vectors of the descriptor (says how many are needed)."
        },
    },
)
def retrain(
    session: SessionDep,
    settings: SettingsDep,
    body: Annotated[RetrainIn | None, Body()] = None,
) -> RetrainOut:
    """Queue a training job on every ready clip (labeled and unlabeled).

    It trains on `descriptor` (by default the configured one, `KINEMETRIC_DESCRIPTOR`), using
    the ready clips that have vectors of it; the model records it and is only ever applied to
    vectors of it.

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


@router.post("/blobs/gc", summary="Remove stored files no clip needs")
def collect_unreferenced_blobs(
    session: SessionDep,
    settings: SettingsDep,
    blobs: BlobsDep,
    grace_s: Annotated[
        float | None,
        Query(
            ge=0,
            le=10**9,
            description="Keep unreferenced blobs written less than this many seconds ago "
            "(default KINEMETRIC_BLOB_GC_GRACE_S).",
        ),
    ] = None,
) -> BlobCollectionOut:
    """Delete every blob that no live clip, and no running ingest job, names.

    Deleting a clip already removes its files; this also collects what a crashed upload left
    (a zip cut before its transaction committed stores no clip, but may have stored blobs).
    Safe while uploads run: they share a lock with the collection.
    """
    grace = settings.blob_gc_grace_s if grace_s is None else grace_s
    return BlobCollectionOut(**collect_blobs(session, blobs, grace_s=grace).to_dict())


@router.post(
    "/reindex",
    status_code=202,
    summary="Recompute every clip's vector for a descriptor",
    responses={
        409: {"description": "A reindex or a training job is already queued or running."},
        422: {"description": "An unknown descriptor (the message names the known ones)."},
    },
)
def reindex(
    session: SessionDep,
    settings: SettingsDep,
    body: Annotated[ReindexIn | None, Body()] = None,
) -> ReindexOut:
    """Queue a reindex job to `descriptor`, by default the configured one (`KINEMETRIC_DESCRIPTOR`).

    The job recomputes, from each clip's stored file, the vector of the descriptor for every
    ready clip that lacks one, in committed batches (a crash resumes where it stopped). Searches
    keep answering from the old vectors and the active model meanwhile. When every clip is done,
    the Euclidean search moves to the new descriptor and, when there are enough labels, a
    training on it is queued (`activate: auto`): `learned` searches switch to the new
    descriptor once that model is trained and activated. Follow it with `GET /v1/jobs/{job_id}`.
    """
    return training.request_reindex(session, settings, body)
