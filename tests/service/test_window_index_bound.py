"""The Euclidean window index's memory bound (KINEMETRIC_MAX_EUCLIDEAN_WINDOW_BYTES).

Without a model, segment search keeps every window's raw descriptor (3,655 float32 values under
``motion@1``: 684 MB per indexed hour). Over the bound it must answer a clear 409 naming the sizes
and the fix, before reading a blob, and clip search and a model's segment search must go on.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from kinemetric import synth
from service.api.app import create_app
from service.core.settings import Settings
from service.core.window_index import (
    RawWindows,
    WindowIndex,
    WindowIndexTooLarge,
    build_window_index,
    window_index_bytes,
)
from tests.service.helpers import install_model, upload
from worker.jobs import ingest
from worker.loop import Worker

SETTING = "KINEMETRIC_MAX_EUCLIDEAN_WINDOW_BYTES"


def _raw(n: int, dim: int, reads: list[int]) -> RawWindows:
    def read() -> np.ndarray:
        reads.append(n)
        return np.ones((n, dim), dtype=np.float32)

    start = np.arange(n, dtype=np.float64)
    return RawWindows("sha", start, start + 1.0, np.ones(n), read)


def test_window_index_bytes_is_what_the_index_holds() -> None:
    reads: list[int] = []
    index = build_window_index(
        ["c_1", "c_2"], lambda ids: {c: _raw(7, 5, reads) for c in ids}, np.asarray
    )
    assert isinstance(index, WindowIndex) and index.size == 14
    assert index.nbytes == window_index_bytes(14, 5) + index.offsets.nbytes


def test_a_bound_refuses_before_reading_any_blob() -> None:
    reads: list[int] = []

    def load(ids):
        return {c: _raw(100, 3655, reads) for c in ids}

    need = window_index_bytes(200, 3655)
    with pytest.raises(WindowIndexTooLarge) as caught:
        build_window_index(
            ["c_1", "c_2"], load, np.asarray, max_bytes=need - 1, dim=3655, setting=SETTING
        )
    assert reads == []  # refused from the rows: no blob read
    err = caught.value
    assert (err.n_windows, err.dim, err.nbytes, err.limit) == (200, 3655, need, need - 1)
    assert "200 windows of 3,655 values" in str(err) and SETTING in str(err)
    index = build_window_index(["c_1", "c_2"], load, np.asarray, max_bytes=need, dim=3655)
    assert index.size == 200 and reads == [100, 100]  # at the bound exactly: built
    with pytest.raises(ValueError, match="dim"):
        build_window_index(["c_1"], load, np.asarray, max_bytes=need)


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    """The service's test settings (conftest.py) with ``motion@1`` and a bound of 100 kB."""
    bounded = settings.model_copy(
        update={
            "descriptor": "motion@1",
            "max_upload_bytes": 8 << 20,
            "max_euclidean_window_bytes": 100_000,  # 6 windows of motion@1; the take has more
        }
    )
    with TestClient(create_app(bounded)) as c:
        yield c


def test_segment_search_over_the_bound_is_409_and_a_model_lifts_it(client) -> None:
    app = client.app
    walk = synth.generate("walk", seed=2, n_frames=240, proportion_jitter=0.0)  # 8 s
    squat = synth.generate("squat", seed=2, n_frames=120, proportion_jitter=0.0)
    take = upload(client, walk.to_bvh().encode(), filename="take.bvh").json()["id"]
    other = upload(client, squat.to_bvh().encode(), filename="squat.bvh").json()["id"]
    worker = Worker(
        app.state.settings, app.state.session_factory, "w1", handlers={"ingest": ingest.HANDLER}
    )
    while worker.run_once():
        pass
    body = {"clip_id": other, "target": "segments", "k": 3}
    for _ in range(2):  # the refusal is remembered by the snapshot, and says the same
        r = client.post("/v1/search", json=body)
        assert r.status_code == 409, r.text
        detail = r.json()["detail"]
        assert "Euclidean" in detail and SETTING in detail and "POST /v1/admin/retrain" in detail
        assert "3,655 values" in detail and "MB" in detail
    r = client.post("/v1/search", json={"clip_id": other, "k": 3})  # clip search is not bounded
    assert r.status_code == 200 and r.json()["results"][0]["clip_id"] == take
    scale = app.state.index.current().feature_scale
    w = np.random.default_rng(0).standard_normal((16, scale.shape[0])) / 8.0
    install_model(app, w, scale, descriptor="motion@1")
    r = client.post("/v1/search", json={**body, "metric": "learned"})
    assert r.status_code == 200, r.text
    assert r.json()["model_version"] == 1 and r.json()["results"][0]["clip_id"] == take
    r = client.post("/v1/search", json={**body, "metric": "euclidean"})  # asked for: still bound
    assert r.status_code == 409 and SETTING in r.json()["detail"]
