"""The web UI: the static files of ``service/api/static/ui`` served under ``/ui/``.

Plain HTML, CSS and ES modules, no build step. ``/ui`` redirects to ``/ui/``, which is
``index.html``; every other file is looked up inside the UI folder only (no ``..``, no hidden
files, no symlink out of it), with its content type fixed by extension so that browsers accept
the modules (``text/javascript``) whatever the host's ``mimetypes`` table says. Files are
revalidated on every load (``no-cache`` with an ``ETag``), so a new release shows at once.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, RedirectResponse, Response

from service.api.errors import NotFound

__all__ = ["CONTENT_TYPES", "STATIC_DIR", "router"]

STATIC_DIR = Path(__file__).resolve().parent.parent / "static" / "ui"
"""Folder of the UI's files."""

CONTENT_TYPES: dict[str, str] = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".json": "application/json",
}
"""The extensions served, with their content types; any other file is a 404."""

_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; "
    "frame-ancestors 'none'"
)

router = APIRouter(tags=["ui"], include_in_schema=False)


def _resolve(relative: str) -> Path:
    """Return the UI file at ``relative``, refusing anything outside the UI folder.

    Raises
    ------
    NotFound
        When the path leaves the folder, names a hidden file or folder, holds a control
        character or a backslash, ends with a slash, has an extension that is not served, or
        is no file.
    """
    parts = [p for p in relative.split("/") if p]
    if (relative and relative.endswith("/")) or any(
        p.startswith(".") or "\\" in p or not p.isprintable() for p in parts
    ):
        raise NotFound(f"no UI file {relative!r}")
    root = STATIC_DIR.resolve()
    candidate = root.joinpath(*parts).resolve() if parts else root / "index.html"
    if (
        not candidate.is_relative_to(root)
        or candidate.suffix not in CONTENT_TYPES
        or not candidate.is_file()
    ):
        raise NotFound(f"no UI file {relative!r}")
    return candidate


def _etag(path: Path) -> str:
    stat = path.stat()
    key = f"{path.name}:{stat.st_size}:{stat.st_mtime_ns}".encode()
    return '"' + hashlib.sha256(key).hexdigest()[:32] + '"'


def _serve(request: Request, path: Path) -> Response:
    etag = _etag(path)
    headers = {
        "Cache-Control": "no-cache",
        "ETag": etag,
        "X-Content-Type-Options": "nosniff",
    }
    if path.suffix == ".html":
        headers["Content-Security-Policy"] = _CSP
        headers["Referrer-Policy"] = "same-origin"
    if etag in {tag.strip() for tag in request.headers.get("if-none-match", "").split(",")}:
        return Response(status_code=304, headers=headers)
    return FileResponse(path, media_type=CONTENT_TYPES[path.suffix], headers=headers)


@router.api_route("/", methods=["GET", "HEAD"])
def root_redirect(request: Request) -> RedirectResponse:
    """Redirect the bare address to the web page (``/ui/``); 307, so it may change later."""
    root = request.scope.get("root_path", "").rstrip("/")
    return RedirectResponse(f"{root}/ui/", status_code=307)


@router.api_route("/ui", methods=["GET", "HEAD"])
def ui_redirect(request: Request) -> RedirectResponse:
    """Redirect ``/ui`` to ``/ui/``, so that the page's relative links resolve under it."""
    root = request.scope.get("root_path", "").rstrip("/")
    return RedirectResponse(f"{root}/ui/", status_code=308)


@router.api_route("/ui/", methods=["GET", "HEAD"])
def ui_index(request: Request) -> Response:
    """Serve the page (``index.html``)."""
    return _serve(request, _resolve(""))


@router.api_route("/ui/{path:path}", methods=["GET", "HEAD"])
def ui_file(path: str, request: Request) -> Response:
    """Serve one static file of the UI."""
    return _serve(request, _resolve(path))
