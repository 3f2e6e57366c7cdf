"""Schemathesis against the service's own OpenAPI document, in process (ASGI).

Every operation gets generated requests, valid and invalid; each answer must not be a 5xx, must
use a documented status code and content type, and must match the documented response schema.
The run is bounded (``MAX_EXAMPLES`` per operation) so it stays well under a minute in CI.
"""

from __future__ import annotations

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

from service.app import create_app
from service.settings import Settings
from tests.reliability.conftest import ADMIN_TOKEN, API_KEY, make_settings
from tests.service.conftest import bvh_bytes, make_ready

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


@pytest.fixture(scope="module")
def fuzzed_app(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("schema")
    settings_ = make_settings(
        f"sqlite:///{tmp / 'kinemetric.db'}", tmp / "data", api_keys=(API_KEY,)
    )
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


def _operations() -> list[tuple[str, str]]:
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
