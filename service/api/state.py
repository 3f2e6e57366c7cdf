"""The app's shared objects, typed: what :func:`service.api.app.create_app` builds once per app.

``app.state`` of an app built by ``create_app`` is an :class:`AppState`: a Starlette ``State``
(so ``app.state.session_factory`` reads as before) whose attributes are declared here with their
types, so that the type checker knows what a route or dependency gets. Routes and dependencies
reach it through :func:`state_of` (``state_of(request).settings``), which refuses an app that
``create_app`` did not build instead of failing later on a missing attribute. A route may still
keep a cache of its own on it, created on first use (``routes/skeleton.py`` does).
"""

from __future__ import annotations

from pathlib import Path

from fastapi import Request
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker
from starlette.applications import Starlette
from starlette.datastructures import State

from service.api.metrics import ServiceMetrics
from service.core.blobstore import BlobStore
from service.core.index import SearchIndex
from service.core.modelstore import ModelStore
from service.core.settings import Settings

__all__ = ["AppState", "app_state", "state_of"]


class AppState(State):
    """The objects of one app, built by ``create_app`` and shared by every request.

    Attributes
    ----------
    settings : Settings
        The configuration the app was built with.
    installation_id : str or None
        The installation id the database and the data folder share (None when not recorded).
    engine : Engine
        The database engine (disposed of when the app shuts down).
    session_factory : sessionmaker of Session
        Opens the sessions of the requests, the embedded worker and the index.
    blobs : BlobStore
        The uploaded files, by content hash.
    models : ModelStore
        The model files.
    index : SearchIndex
        The k-NN index of the ready clips.
    admin_token : str
        The token ``/v1/admin`` routes require.
    admin_token_path : Path or None
        The file a generated admin token was written to (None when the settings gave one).
    metrics : ServiceMetrics
        The Prometheus registry of ``/metrics``.
    """

    settings: Settings
    installation_id: str | None
    engine: Engine
    session_factory: sessionmaker[Session]
    blobs: BlobStore
    models: ModelStore
    index: SearchIndex
    admin_token: str
    admin_token_path: Path | None
    metrics: ServiceMetrics

    def __init__(
        self,
        *,
        settings: Settings,
        installation_id: str | None,
        engine: Engine,
        session_factory: sessionmaker[Session],
        blobs: BlobStore,
        models: ModelStore,
        index: SearchIndex,
        admin_token: str,
        admin_token_path: Path | None,
        metrics: ServiceMetrics,
    ) -> None:
        super().__init__(
            {
                "settings": settings,
                "installation_id": installation_id,
                "engine": engine,
                "session_factory": session_factory,
                "blobs": blobs,
                "models": models,
                "index": index,
                "admin_token": admin_token,
                "admin_token_path": admin_token_path,
                "metrics": metrics,
            }
        )


def state_of(request: Request) -> AppState:
    """Return the :class:`AppState` of the app serving ``request``.

    Raises
    ------
    RuntimeError
        When the app was not built by :func:`service.api.app.create_app`.
    """
    return app_state(request.app)


def app_state(app: Starlette) -> AppState:
    """Return the :class:`AppState` of ``app``.

    Raises
    ------
    RuntimeError
        When the app was not built by :func:`service.api.app.create_app`.
    """
    state = app.state
    if not isinstance(state, AppState):
        raise RuntimeError(
            f"app.state is a {type(state).__name__}, not an AppState: build the app with "
            "service.api.app.create_app"
        )
    return state
