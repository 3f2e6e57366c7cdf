"""The app the browser tests serve: ``create_app`` from the environment, with the UI routers.

Run by uvicorn in a subprocess (``uvicorn --factory tests.ui._app:build_app``). The two routers
are included here only when ``create_app`` does not include them itself yet, so the tests check
the real app as soon as it does.
"""

from __future__ import annotations

from fastapi import FastAPI

from service.app import create_app
from service.routes import skeleton, ui
from service.settings import Settings


def _has_route(app: FastAPI, path: str) -> bool:
    return any(getattr(route, "path", None) == path for route in app.routes)


def build_app() -> FastAPI:
    """Build the service app from the environment's settings, UI routes included."""
    app = create_app(Settings())
    if not _has_route(app, "/ui/"):
        app.include_router(ui.router)
    if not _has_route(app, "/v1/clips/{clip_id}/skeleton"):
        app.include_router(skeleton.router)
    return app
