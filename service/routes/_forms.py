"""Multipart bodies of the upload endpoints: read under the size limit, checked by a form model.

A route reads its body itself (:func:`read_form`) rather than declaring
``Annotated[Model, Form()]``: FastAPI would then parse the whole body with Starlette's form
reader before the route runs, and the upload limit would no longer be enforced while the bytes
arrive (413 before anything is buffered, also for a chunked body). The parts are then validated
by the route's :class:`~service.schemas.FormModel` (:func:`parse_form`), and the body that
``/docs`` shows is generated from that same model (:func:`multipart_body`), so a field's type,
range, default and description are written once.
"""

from __future__ import annotations

from typing import Any, TypeVar, get_args

from fastapi import Request
from pydantic import ValidationError

from service.errors import UnprocessableEntity, format_errors
from service.schemas import FormModel
from service.uploads import MultipartForm, UploadedFile, read_multipart

__all__ = ["multipart_body", "parse_form", "read_form"]

FormT = TypeVar("FormT", bound=FormModel)


async def read_form(request: Request) -> MultipartForm:
    """Read the request's multipart body, refusing it with 413 as soon as it is too large."""
    return await read_multipart(
        request.headers.get("content-type"),
        request.headers.get("content-length"),
        request.stream(),
        max_file_bytes=request.app.state.settings.max_upload_bytes,
    )


def _is_file(annotation: Any) -> bool:
    return annotation is UploadedFile or any(_is_file(arg) for arg in get_args(annotation))


def parse_form(model: type[FormT], form: MultipartForm) -> FormT:
    """Validate the parts of a multipart body with the route's form model.

    Parameters
    ----------
    model : type of FormModel
        The form: file fields (:data:`~service.schemas.FilePart`) and text fields.
    form : MultipartForm
        What :func:`read_form` read.

    Returns
    -------
    FormModel
        The checked fields; a blank text field is left at its default.

    Raises
    ------
    UnprocessableEntity
        For a part the model does not name (when it forbids extras), a missing required file, a
        file sent as text, a part sent twice, or a bad value (the message names the field).
    """
    if model.model_config.get("extra") == "forbid":
        form.reject_unknown(tuple(model.model_fields))
    values: dict[str, Any] = {}
    for name, field in model.model_fields.items():
        if _is_file(field.annotation):
            part = form.file(name, required=field.is_required())
            if part is not None:
                values[name] = part
        else:
            text = form.text(name)
            if text is not None and text.strip():
                values[name] = text
    try:
        return model.model_validate(values)
    except ValidationError as exc:
        raise UnprocessableEntity(format_errors(exc.errors())) from None


def _form_property(schema: dict[str, Any]) -> dict[str, Any]:
    """One form field's schema without the ``null`` alternative (a form cannot send null)."""
    members = [m for m in schema.get("anyOf", ()) if m != {"type": "null"}]
    if len(members) != 1:
        return schema
    rest = {key: value for key, value in schema.items() if key != "anyOf"}
    if rest.get("default", 0) is None:
        del rest["default"]
    return members[0] | rest


def multipart_body(model: type[FormModel]) -> dict[str, Any]:
    """Build the ``openapi_extra`` that documents a multipart body from its form model.

    Parameters
    ----------
    model : type of FormModel
        The route's form.

    Returns
    -------
    dict
        ``{"requestBody": …}`` with the model's fields as ``multipart/form-data`` properties
        (files as ``format: binary``), its required fields, and ``additionalProperties: false``
        when it forbids other parts.
    """
    schema = model.model_json_schema()
    body: dict[str, Any] = {
        "title": schema["title"],
        "type": "object",
        "properties": {name: _form_property(p) for name, p in schema["properties"].items()},
        "required": schema.get("required", []),
    }
    if "additionalProperties" in schema:
        body["additionalProperties"] = schema["additionalProperties"]
    return {
        "requestBody": {
            "required": True,
            "content": {"multipart/form-data": {"schema": body}},
        }
    }
