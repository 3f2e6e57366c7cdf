"""Multipart bodies of the upload endpoints: read under the size limit, documented for /docs."""

from __future__ import annotations

from typing import Any

from fastapi import Request

from service.state import state_of
from service.uploads import MultipartForm, read_multipart

__all__ = ["multipart_body", "read_form"]


async def read_form(request: Request) -> MultipartForm:
    """Read the request's multipart body, refusing it with 413 as soon as it is too large."""
    return await read_multipart(
        request.headers.get("content-type"),
        request.headers.get("content-length"),
        request.stream(),
        max_file_bytes=state_of(request).settings.max_upload_bytes,
    )


def multipart_body(properties: dict[str, dict[str, Any]], required: list[str]) -> dict[str, Any]:
    """Build the ``openapi_extra`` that documents a multipart body the route reads itself."""
    return {
        "requestBody": {
            "required": True,
            "content": {
                "multipart/form-data": {
                    "schema": {"type": "object", "properties": properties, "required": required}
                }
            },
        }
    }
