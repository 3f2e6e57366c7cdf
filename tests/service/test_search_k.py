"""KINEMETRIC_SEARCH_DEFAULT_K and KINEMETRIC_SEARCH_MAX_K set the k of both search endpoints.

Both settings existed and nothing read them (issue 11 item 1): a lower cap was silently ignored.
"""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from kinemetric.synth import generate
from service.core.settings import Settings


@pytest.fixture
def settings(settings: Settings) -> Settings:
    return settings.model_copy(update={"search_default_k": 2, "search_max_k": 4})


def _upload_search(client, **fields):
    query = generate("walk", seed=3).to_bvh().encode()
    files = {"file": ("query.bvh", query, "application/octet-stream")}
    return client.post("/v1/search/upload", files=files, data={"metric": "euclidean", **fields})


def test_a_search_without_k_returns_the_configured_default(client, ready_clips):
    ids = ready_clips[0]
    r = client.post("/v1/search", json={"clip_id": ids[0]})
    assert r.status_code == 200, r.text
    assert len(r.json()["results"]) == 2
    r = _upload_search(client)
    assert r.status_code == 200, r.text
    assert len(r.json()["results"]) == 2


def test_k_above_the_configured_cap_is_422_naming_the_cap(client, ready_clips):
    ids = ready_clips[0]
    assert len(client.post("/v1/search", json={"clip_id": ids[0], "k": 4}).json()["results"]) == 4
    for r in (
        client.post("/v1/search", json={"clip_id": ids[0], "k": 5}),
        _upload_search(client, k="5"),
    ):
        assert r.status_code == 422, r.text
        assert (
            r.json()["detail"] == "k must be an integer in 1..4 (KINEMETRIC_SEARCH_MAX_K=4), got 5"
        )
    assert _upload_search(client, k="4").status_code == 200


def test_the_settings_refuse_a_default_above_the_cap_and_a_cap_above_the_schema(tmp_path):
    with pytest.raises(ValidationError, match="search_default_k=20 exceeds search_max_k=5"):
        Settings(data_dir=tmp_path, search_default_k=20, search_max_k=5)
    with pytest.raises(ValidationError, match="search_max_k"):
        Settings(data_dir=tmp_path, search_max_k=5000)
