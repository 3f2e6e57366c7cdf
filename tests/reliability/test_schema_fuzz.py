"""Schemathesis against the service's own OpenAPI document, in process (ASGI).

Every operation gets generated requests, valid and invalid; each answer must not be a 5xx, must
use a documented status code and content type, and must match the documented response schema.
The run is bounded (``MAX_EXAMPLES`` per operation) so it stays well under a minute in CI, and
runs on SQLite and on Postgres (which refuses NUL in text: ids and filters with NUL were 500s).
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    ignored_auth,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from service.api.app import create_app
from service.core.settings import Settings
from tests.harness import PostgresDatabase
from tests.reliability.helpers import ADMIN_TOKEN, API_KEY, make_settings
from tests.service.helpers import bvh_bytes, make_ready

MAX_EXAMPLES = 40
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    ignored_auth,  # a 2xx with credentials is replayed without them and must then be refused
]
AUTH = {"X-API-Key": API_KEY, "Authorization": f"Bearer {ADMIN_TOKEN}"}


@pytest.fixture(
    scope="module", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
)
def database(request, tmp_path_factory):
    """The fuzzed service's database: a SQLite file, then a fresh Postgres database.

    Postgres refuses text SQLite stores (NUL), so inputs that pass on SQLite can be 500s there.
    """
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path_factory.mktemp('schema-sqlite') / 'kinemetric.db'}"
        return
    with PostgresDatabase(
        request.getfixturevalue("postgres_server"), prefix="kinemetric_rel"
    ) as url:
        yield url


@pytest.fixture(scope="module")
def fuzzed_app(database, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("schema")
    settings_ = make_settings(database, tmp / "data", api_keys=(API_KEY,))
    app = create_app(settings_)
    from fastapi.testclient import TestClient

    with TestClient(app) as client:  # a few clips so that reads and searches find something
        rng = np.random.default_rng(0)
        for i in range(3):
            r = client.post(
                "/v1/clips",
                files={"file": (f"c{i}.bvh", bvh_bytes(i), "application/octet-stream")},
                data={"label": "walk" if i < 2 else "run"},
                headers=AUTH,
            )
            assert r.status_code == 202, r.text
            make_ready(app, r.json()["id"], rng.random(1683))
        yield app


def _operations() -> list[tuple[str, str, GenerationMode]]:
    """``(method, path)`` of every operation, read from an app built on a throwaway folder."""
    with tempfile.TemporaryDirectory() as tmp:
        settings_ = Settings(
            database_url="sqlite://", data_dir=Path(tmp), admin_token=ADMIN_TOKEN, env="test"
        )
        spec = create_app(settings_).openapi()
    cases = []
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            cases.append((method.upper(), path, GenerationMode.POSITIVE))
            if op.get("parameters") or op.get("requestBody") or op.get("security"):
                cases.append((method.upper(), path, GenerationMode.NEGATIVE))  # has inputs
    return cases


OPERATIONS = _operations()


@pytest.fixture(scope="module")
def api_schema(fuzzed_app):
    return schemathesis.openapi.from_asgi("/openapi.json", fuzzed_app)


@pytest.mark.parametrize(
    ("method", "path", "mode"), OPERATIONS, ids=[f"{m} {p} {g.value}" for m, p, g in OPERATIONS]
)
def test_api_conforms_to_its_schema(api_schema, method, path, mode):
    operation = api_schema[path][method]

    @given(case=operation.as_strategy(generation_mode=mode))
    @settings(
        max_examples=MAX_EXAMPLES,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        derandomize=True,
        database=None,
    )
    def run(case):
        case.call_and_validate(headers=AUTH, checks=CHECKS)

    run()


def test_the_document_states_the_error_shape_and_both_admin_credentials(fuzzed_app):
    doc = fuzzed_app.openapi()
    assert doc["components"]["schemas"]["HTTPValidationError"]["properties"]["detail"] == {
        "type": "string",
        "title": "Detail",
        "description": "What went wrong, where.",
    }
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            for code, response in op["responses"].items():
                if code[0] in "45":
                    schema = response["content"]["application/json"]["schema"]
                    assert schema.get("$ref", "").endswith(("/Error", "/HTTPValidationError")), (
                        method,
                        path,
                        code,
                    )
            if path.startswith("/v1/admin/"):
                assert op["security"] == [{"ApiKey": [], "AdminToken": []}], path
            elif path.startswith("/v1/"):
                assert "401" in op["responses"], (method, path)


def _resolve(doc: dict, schema: dict) -> dict:
    ref = schema.get("$ref")
    return doc["components"]["schemas"][ref.rsplit("/", 1)[1]] if ref else schema


def _takes_text(schema: dict) -> bool:
    options = schema.get("anyOf", [schema])
    return any(o.get("type") == "string" and o.get("format") != "binary" for o in options)


def _text_inputs(doc: dict) -> list[tuple[str, str, str, str]]:
    """``(method, path, where, name)`` of every text input the document declares."""
    out = []
    for path, item in doc["paths"].items():
        for method, op in item.items():
            for param in op.get("parameters", []):
                if param["in"] in ("path", "query"):
                    out.append((method.upper(), path, param["in"], param["name"]))
            content = op.get("requestBody", {}).get("content", {})
            for media, where in (("application/json", "json"), ("multipart/form-data", "form")):
                if media in content:
                    schema = _resolve(doc, content[media]["schema"])
                    for name, prop in schema.get("properties", {}).items():
                        if _takes_text(_resolve(doc, prop)):
                            out.append((method.upper(), path, where, name))
    return out


@pytest.mark.parametrize("bad", ["\x00", "\x1b", "\n"], ids=["NUL", "ESC", "LF"])
def test_a_control_character_in_any_text_input_of_the_document_is_a_4xx(fuzzed_app, bad):
    """Every path, query, JSON and form text input the document declares, fed one at a time."""
    from fastapi.testclient import TestClient

    inputs = _text_inputs(fuzzed_app.openapi())
    assert {
        ("GET", "/v1/clips/{clip_id}", "path", "clip_id"),
        ("GET", "/v1/clips", "query", "label"),
        ("POST", "/v1/search", "json", "clip_id"),
        ("POST", "/v1/search/upload", "form", "label"),
    } <= set(inputs)
    value = "c_a" + bad + "b"
    encoded = "".join(f"%{b:02X}" for b in value.encode())
    seen = []
    with TestClient(fuzzed_app) as client:
        for method, path, where, name in inputs:
            url = re.sub(r"\{[^}]+\}", "1", path.replace("{" + name + "}", encoded))
            kwargs: dict = {}
            if where == "query":
                url += f"?{name}={encoded}"
            elif where == "json":
                kwargs["json"] = {name: value}
            elif where == "form":
                kwargs["files"] = {"file": ("q.bvh", bvh_bytes(1), "application/octet-stream")}
                kwargs["data"] = {name: value}
            r = client.request(method, url, headers=AUTH, **kwargs)
            seen.append((method, path, where, name, r.status_code))
            assert 400 <= r.status_code < 500, (method, url, where, name, r.status_code, r.text)
            if where in ("path", "query"):
                assert r.status_code == 422 and "control character" in r.json()["detail"], r.text
    assert len(seen) >= 20, seen
