"""Make the OpenAPI document describe the error answers the service really gives.

FastAPI documents every 422 with its own ``HTTPValidationError`` schema (``detail`` as a list of
objects), while :mod:`service.errors` answers every error in API.md's shape
``{"detail": "<message>"}``. It also cannot know that the API-key dependency answers 401 on every
``/v1`` route, that a JSON body that does not parse gets 400, or that an admin route needs the
API key *and* the admin token (FastAPI lists its two dependencies as alternatives).
:func:`document_errors` corrects the generated document once, when it is first built, so
clients and contract tests (schemathesis) read the truth.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI

from service.schemas import ErrorOut

__all__ = ["ERROR_SCHEMA", "document_errors"]

ERROR_SCHEMA: dict[str, Any] = ErrorOut.model_json_schema()
"""``{"detail": str}``, the body of every 4xx and 5xx answer (:mod:`service.errors`)."""
_ERROR_REF = {"$ref": "#/components/schemas/Error"}
_API_KEY_401 = "Missing or wrong `X-API-Key` (only when the server sets KINEMETRIC_API_KEYS)."
_BAD_JSON_400 = "The body is not valid JSON."
_BODY_413 = "The body is larger than KINEMETRIC_MAX_JSON_BYTES."


def _patch(doc: dict[str, Any]) -> None:
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    schemas["Error"] = ERROR_SCHEMA
    if "HTTPValidationError" in schemas:  # what a 422 really holds
        schemas["HTTPValidationError"] = ERROR_SCHEMA | {"title": "HTTPValidationError"}
    for path_item in doc.get("paths", {}).values():
        for operation in path_item.values():
            responses = operation.setdefault("responses", {})
            names = {name for req in operation.get("security", []) for name in req}
            if {"ApiKey", "AdminToken"} <= names:  # both are needed, not either (a list is OR)
                operation["security"] = [{"ApiKey": [], "AdminToken": []}]
            if "ApiKey" in names and "401" not in responses:
                responses["401"] = {"description": _API_KEY_401}
            body = operation.get("requestBody", {}).get("content", {})
            if "application/json" in body and "400" not in responses:
                responses["400"] = {"description": _BAD_JSON_400}
            if "application/json" in body and "413" not in responses:
                responses["413"] = {"description": _BODY_413}
            for code, response in responses.items():
                if code[0] in "45" and "content" not in response:
                    response["content"] = {"application/json": {"schema": _ERROR_REF}}


def document_errors(app: FastAPI) -> None:
    """Wrap ``app.openapi`` so the built document carries the real error responses.

    Adds the ``Error`` schema (``{"detail": str}``) to every 4xx/5xx response that has no
    content, makes ``HTTPValidationError`` that same shape, documents 401 on operations that
    take the API key and 400 and 413 on operations with a JSON body, and makes the admin operations
    require the API key and the admin token together.

    Parameters
    ----------
    app : FastAPI
        The application, with all its routes included.
    """
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            _patch(build())  # FastAPI caches what build() returns in app.openapi_schema
        return app.openapi_schema  # type: ignore[return-value]

    app.openapi = openapi  # type: ignore[method-assign]
