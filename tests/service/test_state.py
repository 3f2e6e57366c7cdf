"""The typed app state: what create_app builds, and the accessor's refusal of another app."""

from __future__ import annotations

import pytest
from fastapi import FastAPI, Request
from fastapi.testclient import TestClient

from service.api.state import AppState, app_state, state_of
from service.core.blobstore import BlobStore
from service.core.index import SearchIndex


def test_create_app_puts_a_typed_state_on_the_app(app, settings):
    state = app_state(app)
    assert isinstance(state, AppState)
    assert state.settings is settings
    assert isinstance(state.blobs, BlobStore) and isinstance(state.index, SearchIndex)
    assert app.state.session_factory is state.session_factory  # the attribute reads stay


def test_state_of_refuses_an_app_create_app_did_not_build():
    other = FastAPI()

    @other.get("/x")
    def read(request: Request) -> str:
        return type(state_of(request)).__name__

    with (
        TestClient(other, raise_server_exceptions=True) as client,
        pytest.raises(RuntimeError, match="not an AppState"),
    ):
        client.get("/x")
