"""``/docs`` and ``/redoc`` served wholly by this process: they work with no internet.

FastAPI's default pages load Swagger UI and ReDoc from a CDN, so on an offline studio network
they are blank. Here the pages are FastAPI's own (:func:`fastapi.openapi.docs.get_swagger_ui_html`
and :func:`~fastapi.openapi.docs.get_redoc_html`, as in FastAPI's "Self-hosting JavaScript and
CSS for docs"), pointed at the JavaScript, CSS and icon that the pinned PyPI package
``fastapi-offline`` ships (``swagger-ui-bundle.js``, ``swagger-ui.css``,
``redoc.standalone.js``, ``favicon.png``), served under :data:`ASSETS_URL`. ReDoc's Google
fonts are left out, so nothing leaves the server.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

__all__ = ["ASSETS_DIR", "ASSETS_URL", "install_docs"]

ASSETS_URL = "/docs-assets"
"""Where the documentation pages' JavaScript, CSS and icon are served."""

ASSETS_DIR = Path(str(files("fastapi_offline") / "static"))
"""The folder of those files, inside the installed ``fastapi-offline`` package."""

_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; font-src 'self' data:; connect-src 'self'; "
    "worker-src 'self' blob:; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)
"""The pages' Content-Security-Policy: nothing is loaded from another host (ReDoc's side menu
links a logo on a CDN; the browser does not even ask for it). The pages' own start-up scripts
are inline, hence ``'unsafe-inline'``; the pages hold no user data."""


def _offline(page: HTMLResponse) -> HTMLResponse:
    page.headers["Content-Security-Policy"] = _CSP
    return page


def install_docs(app: FastAPI) -> None:
    """Add ``/docs``, its OAuth2 redirect, ``/redoc`` and the assets they load to ``app``.

    ``app`` must be built with ``docs_url=None, redoc_url=None`` (so FastAPI does not add its
    CDN pages). The pages honour the ASGI ``root_path``, like FastAPI's own.

    Parameters
    ----------
    app : FastAPI
        The application.
    """
    app.mount(ASSETS_URL, StaticFiles(directory=ASSETS_DIR), name="docs-assets")
    openapi_url = app.openapi_url or "/openapi.json"
    redirect_url = app.swagger_ui_oauth2_redirect_url or "/docs/oauth2-redirect"

    @app.get("/docs", include_in_schema=False)
    def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "").rstrip("/")
        return _offline(
            get_swagger_ui_html(
                openapi_url=f"{root}{openapi_url}",
                title=f"{app.title} - Swagger UI",
                oauth2_redirect_url=f"{root}{redirect_url}",
                swagger_js_url=f"{root}{ASSETS_URL}/swagger-ui-bundle.js",
                swagger_css_url=f"{root}{ASSETS_URL}/swagger-ui.css",
                swagger_favicon_url=f"{root}{ASSETS_URL}/favicon.png",
                swagger_ui_parameters=app.swagger_ui_parameters,
            )
        )

    @app.get(redirect_url, include_in_schema=False)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "").rstrip("/")
        return _offline(
            get_redoc_html(
                openapi_url=f"{root}{openapi_url}",
                title=f"{app.title} - ReDoc",
                redoc_js_url=f"{root}{ASSETS_URL}/redoc.standalone.js",
                redoc_favicon_url=f"{root}{ASSETS_URL}/favicon.png",
                with_google_fonts=False,
            )
        )
