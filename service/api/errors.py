"""Every error the HTTP layer can answer with, mapped to a status code in one place.

Use cases raise the :class:`ServiceError` subclasses below (or let the library's
:class:`~kinemetric.errors.MotionParseError` through); :func:`install_error_handlers` turns them
into API.md's shape ``{"detail": "<message a person can act on>"}``. Nothing else in the service
builds an error response, so the mapping stays consistent and a bad input never becomes a 500.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from kinemetric.errors import ClipTooLongError, FormatError, MotionParseError
from service.api.inputs import MAX_DETAIL_CHARS, shorten, shown
from service.core.window_index import WindowIndexTooLarge

__all__ = [
    "BadRequest",
    "Conflict",
    "Forbidden",
    "NotFound",
    "PayloadTooLarge",
    "ServiceError",
    "ServiceUnavailable",
    "Unauthorized",
    "UnprocessableEntity",
    "UnsupportedFormat",
    "format_errors",
    "install_error_handlers",
]

log = logging.getLogger(__name__)


class ServiceError(Exception):
    """An error with an HTTP status and a message for the client.

    Parameters
    ----------
    detail : str
        What went wrong and what to do about it; sent as ``{"detail": detail}``.
    headers : dict of str to str, optional
        Extra response headers (``WWW-Authenticate`` for 401).
    """

    status_code = 500

    def __init__(self, detail: str, *, headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.headers = headers


class BadRequest(ServiceError):
    """400: the request cannot be understood at all (a broken multipart body)."""

    status_code = 400


class Unauthorized(ServiceError):
    """401: a missing or wrong credential."""

    status_code = 401


class Forbidden(ServiceError):
    """403: the credential is valid but not enough."""

    status_code = 403


class NotFound(ServiceError):
    """404: no such clip, model or job."""

    status_code = 404


class Conflict(ServiceError):
    """409: the resource is in a state that forbids the call (clip not ready, training running)."""

    status_code = 409


class PayloadTooLarge(ServiceError):
    """413: an upload, zip or clip too large for the server.

    An upload over ``max_upload_bytes``, a zip over its entry or size limits, or a clip whose
    features ran out of memory. A clip over ``max_frames`` is the library's
    :class:`~kinemetric.errors.ClipTooLongError`, also answered 413.
    """

    status_code = 413


class UnsupportedFormat(ServiceError):
    """415: the bytes are not a motion format the service knows (decided by content)."""

    status_code = 415


class UnprocessableEntity(ServiceError):
    """422: well-formed request with wrong values (bad params, too few labeled clips)."""

    status_code = 422


class ServiceUnavailable(ServiceError):
    """503: a dependency (the database, its schema) is not ready."""

    status_code = 503


def _json(status: int, detail: object, headers: dict[str, str] | None = None) -> JSONResponse:
    if isinstance(detail, str):  # a last bound on what any message can echo of a request
        detail = shorten(detail, MAX_DETAIL_CHARS)
    return JSONResponse(status_code=status, content={"detail": detail}, headers=headers)


def _is_json(content_type: str | None) -> bool:
    media = (content_type or "").split(";", 1)[0].strip().lower()
    return media == "application/json" or media.endswith("+json")


def format_errors(errors: Sequence[Any], content_type: str | None = None) -> str:
    """One readable sentence from pydantic's error list: ``body.k: Input should be ...``.

    A JSON body sent without a JSON ``Content-Type`` is read as bytes and fails as "not an
    object"; the sentence then says what to send instead.

    Parameters
    ----------
    errors : sequence of dict
        ``ValidationError.errors()`` of a request body or a multipart form model.
    content_type : str, optional
        The request's ``Content-Type``, for that hint.

    Returns
    -------
    str
        ``"<field>: <message>"`` per error, joined by ``"; "``; a validator's own message that
        already names its field is kept as it is.
    """
    parts = []
    for err in errors:
        loc = ".".join(str(p) for p in err.get("loc", ()) if p != "body") or "body"
        msg = str(err.get("msg", "invalid value")).removeprefix("Value error, ")
        # a validator's own message already names its field: "label must not be empty"
        parts.append(msg if msg.startswith((f"{loc} ", f"{loc}.")) else f"{loc}: {msg}")
        if (
            tuple(err.get("loc", ())) == ("body",)
            and err.get("type") in ("model_attributes_type", "dict_type")
            and not _is_json(content_type)
        ):
            parts[-1] = (
                "the body must be a JSON object sent with 'Content-Type: application/json' "
                f"(got Content-Type {shown(content_type or 'none')})"
            )
    return "; ".join(parts) or "invalid request"


_UNPARSED_BODY = "There was an error parsing the body"  # FastAPI's 400 when json.loads raises


def unreadable_json(cause: BaseException) -> str:
    """Say why a JSON body under the size limit could not be read (FastAPI's 400 names nothing).

    Parameters
    ----------
    cause : BaseException
        What reading the body raised (not a ``JSONDecodeError``: that one is a 422).

    Returns
    -------
    str
        The message of the 400.
    """
    if isinstance(cause, RecursionError):
        return "the JSON body nests arrays or objects too deeply to be read; send a flat object"
    if isinstance(cause, UnicodeDecodeError):
        return (
            f"the JSON body is not UTF-8 text: byte 0x{cause.object[cause.start]:02x} at "
            f"position {cause.start}"
        )
    if isinstance(cause, ValueError) and "digits" in str(cause):
        return (
            f"the JSON body holds a number of more than {sys.get_int_max_str_digits()} digits, "
            "more than can be read"
        )
    return f"the JSON body could not be read: {type(cause).__name__}"


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers that map every known error to its status code.

    Parameters
    ----------
    app : FastAPI
        The application to configure.
    """

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return _json(exc.status_code, exc.detail, exc.headers)

    @app.exception_handler(FormatError)
    async def _format_error(request: Request, exc: FormatError) -> JSONResponse:
        return _json(415, str(exc))

    @app.exception_handler(ClipTooLongError)
    async def _too_long(request: Request, exc: ClipTooLongError) -> JSONResponse:
        # More frames than KINEMETRIC_MAX_FRAMES: the message names the limit and the clip's.
        return _json(413, f"{exc} (KINEMETRIC_MAX_FRAMES)")

    @app.exception_handler(MotionParseError)
    async def _parse_error(request: Request, exc: MotionParseError) -> JSONResponse:
        return _json(422, str(exc))

    @app.exception_handler(WindowIndexTooLarge)
    async def _windows_too_large(request: Request, exc: WindowIndexTooLarge) -> JSONResponse:
        # Segment search without a model: the raw windows would not fit the process's bound.
        return _json(
            409,
            f"segment search under the Euclidean metric is refused: {exc}. Train and activate "
            f'a model (POST /v1/admin/retrain) and search segments with "metric": "learned" '
            f"(its window index holds the model's few dimensions per window, not {exc.dim:,}), "
            f"or raise {exc.setting}",
        )

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return _json(422, format_errors(exc.errors(), request.headers.get("content-type")))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail
        if exc.status_code == 400 and detail == _UNPARSED_BODY and exc.__cause__ is not None:
            detail = unreadable_json(exc.__cause__)
        return _json(exc.status_code, detail, getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        # A bug, not a bad input: logged with its traceback, answered without one.
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _json(500, "internal error; the server log has the details")
