"""FastAPI dependencies: the app's shared objects, sessions, repositories and credentials.

The dependencies that only read ``app.state`` or compare headers are ``async``, so FastAPI runs
them on the event loop instead of handing each one to the thread pool (a thread hand-off per
dependency cost milliseconds per request on a busy machine).

Routes declare what they need with the ``Annotated`` aliases below (``SessionDep``, ``IndexDep``…);
everything lives on ``app.state``, a typed :class:`~service.api.state.AppState` (built by
:func:`service.api.app.create_app`, read through :func:`~service.api.state.state_of`), so tests that
build their own app with their own :class:`~service.core.settings.Settings` get their own objects.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session, sessionmaker

from service.api.auth import API_KEY_HEADER, check_admin_token, check_api_key
from service.api.errors import UnprocessableEntity
from service.api.inputs import has_control_characters, shown
from service.api.state import state_of
from service.core.blobstore import BlobStore
from service.core.db.queue import JobRepository
from service.core.db.repositories import ClipRepository, ModelRepository
from service.core.index import SearchIndex
from service.core.settings import Settings

__all__ = [
    "AdminDep",
    "BlobsDep",
    "ClipRepoDep",
    "IndexDep",
    "JobRepoDep",
    "ModelRepoDep",
    "SessionDep",
    "SessionFactoryDep",
    "SettingsDep",
    "get_session",
    "refuse_control_characters",
    "require_admin",
    "require_api_key",
]


async def get_settings(request: Request) -> Settings:
    """Return the app's settings."""
    return state_of(request).settings


async def get_session_factory(request: Request) -> sessionmaker[Session]:
    """Return the app's session factory."""
    return state_of(request).session_factory


def get_session(request: Request) -> Iterator[Session]:
    """Open a session for one request and close it afterwards (the use case commits)."""
    with state_of(request).session_factory() as session:
        yield session


async def get_index(request: Request) -> SearchIndex:
    """Return the app's search index."""
    return state_of(request).index


async def get_blobs(request: Request) -> BlobStore:
    """Return the app's blob store."""
    return state_of(request).blobs


SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionFactoryDep = Annotated[sessionmaker[Session], Depends(get_session_factory)]
SessionDep = Annotated[Session, Depends(get_session)]
IndexDep = Annotated[SearchIndex, Depends(get_index)]
BlobsDep = Annotated[BlobStore, Depends(get_blobs)]


def get_clip_repo(session: SessionDep) -> ClipRepository:
    """Return a clip repository on the request's session."""
    return ClipRepository(session)


def get_job_repo(session: SessionDep) -> JobRepository:
    """Return a job repository on the request's session."""
    return JobRepository(session)


def get_model_repo(session: SessionDep) -> ModelRepository:
    """Return a model repository on the request's session."""
    return ModelRepository(session)


ClipRepoDep = Annotated[ClipRepository, Depends(get_clip_repo)]
JobRepoDep = Annotated[JobRepository, Depends(get_job_repo)]
ModelRepoDep = Annotated[ModelRepository, Depends(get_model_repo)]


_api_key_scheme = APIKeyHeader(
    name=API_KEY_HEADER,
    auto_error=False,
    scheme_name="ApiKey",
    description="Needed on every /v1 call when the server sets KINEMETRIC_API_KEYS.",
)
_admin_scheme = HTTPBearer(
    auto_error=False,
    scheme_name="AdminToken",
    description="The admin token: KINEMETRIC_ADMIN_TOKEN, or the admin_token file in the data "
    "folder when it was generated.",
)


async def require_api_key(
    request: Request, _key: Annotated[str | None, Security(_api_key_scheme)] = None
) -> None:
    """Refuse the call when API keys are configured and ``X-API-Key`` holds none of them."""
    check_api_key(request, state_of(request).settings.api_keys)


async def require_admin(
    request: Request,
    _credentials: Annotated[HTTPAuthorizationCredentials | None, Security(_admin_scheme)] = None,
) -> None:
    """Refuse the call without ``Authorization: Bearer <admin token>``."""
    check_admin_token(request.headers.get("authorization"), state_of(request).admin_token)


AdminDep = Annotated[None, Depends(require_admin)]


async def refuse_control_characters(request: Request) -> None:
    """Refuse a query or path parameter holding a control character (NUL, newline…) with 422.

    Every ``/v1`` route depends on this (``create_app`` adds it to the routers, after the API
    key check), so no filter, cursor or id with such a character reaches a use case or the
    database: Postgres cannot hold NUL in text and answered 500.
    """
    for where, params in (
        ("query", request.query_params.multi_items()),
        ("path", request.path_params.items()),
    ):
        for name, value in params:
            if has_control_characters(name) or (
                isinstance(value, str) and has_control_characters(value)
            ):
                raise UnprocessableEntity(
                    f"the {where} parameter {shown(name)} must not contain control characters "
                    f"(NUL, tabs, line breaks…), got {shown(value)}"
                )
