"""A size limit on every request body that is not a multipart upload (JSON bodies).

The upload routes (``multipart/form-data`` in the OpenAPI document: ``POST /v1/clips``,
``/v1/search/upload``, ``/v1/skeleton``) stream their bodies through their own reader under
``max_upload_bytes`` (:mod:`service.api.uploads`). Every other route's body is read whole into
memory by FastAPI, and had no limit at all: a 20 MB ``clip_id`` was read, parsed and echoed back in
a 20 MB 404. :class:`BodyLimitMiddleware` refuses such a body with 413 before the application sees
it: up front when ``Content-Length`` announces more than ``max_json_bytes``, otherwise (a chunked
body) as soon as the bytes received pass it.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

__all__ = ["BodyLimitMiddleware", "multipart_operations"]


def multipart_operations(openapi: dict[str, Any]) -> frozenset[tuple[str, str]]:
    """Return ``(METHOD, path)`` of the operations whose body is ``multipart/form-data``.

    Parameters
    ----------
    openapi : dict
        The application's OpenAPI document.

    Returns
    -------
    frozenset of (str, str)
        The upload operations, which read (and limit) their bodies themselves.
    """
    out = set()
    for path, item in openapi.get("paths", {}).items():
        for method, operation in item.items():
            content = (operation.get("requestBody") or {}).get("content", {})
            if "multipart/form-data" in content:
                out.add((method.upper(), path))
    return frozenset(out)


class BodyLimitMiddleware:
    """Pure ASGI middleware answering 413 to a non-upload body over ``max_bytes``.

    The body is read (up to the limit) before the application runs and handed to it whole, so
    a route never starts on a body it would have to refuse halfway.

    Parameters
    ----------
    app : ASGI app
        The wrapped application.
    max_bytes : int
        Largest body accepted, in bytes (``KINEMETRIC_MAX_JSON_BYTES``).
    uploads : callable returning a set of (str, str)
        ``(METHOD, path)`` of the upload routes, which are passed through untouched; called once,
        on the first request (the OpenAPI document is built from the routes by then).
    """

    def __init__(
        self, app: Any, *, max_bytes: int, uploads: Callable[[], frozenset[tuple[str, str]]]
    ) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self._uploads_of = uploads
        self._uploads: frozenset[tuple[str, str]] | None = None

    def _too_large(self) -> bytes:
        detail = (
            f"the request body is larger than the limit of {self.max_bytes} bytes "
            "(KINEMETRIC_MAX_JSON_BYTES); motion files go to the multipart upload routes"
        )
        return json.dumps({"detail": detail}).encode()

    async def _refuse(self, send: Any) -> None:
        body = self._too_large()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        """Check the body size, then run the application on the buffered body."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self._uploads is None:
            self._uploads = self._uploads_of()
        if (scope.get("method", "GET"), scope.get("path", "")) in self._uploads:
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    announced = int(value)
                except ValueError:
                    break  # the server refuses a broken Content-Length itself
                if announced > self.max_bytes:
                    await self._refuse(send)
                    return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away: let the app see it
                first = message
                break
            body = message.get("body", b"")
            size += len(body)
            if size > self.max_bytes:
                await self._refuse(send)
                return
            chunks.append(body)
            if not message.get("more_body", False):
                first = {"type": "http.request", "body": b"".join(chunks), "more_body": False}
                break
        replayed = False

        async def replay() -> dict[str, Any]:
            nonlocal replayed
            if not replayed:
                replayed = True
                return first
            return await receive()

        await self.app(scope, replay, send)
