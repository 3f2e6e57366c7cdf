"""Issue 10 item 2: ``KINEMETRIC_MAX_FRAMES`` caps clips by frames after resampling to 30 fps.

Memory follows frames, not bytes (a one-channel BVH holds a frame in 2 bytes), so the cap is on
frames: over it, ``/v1/search/upload`` and ``/v1/skeleton`` answer 413 naming the limit, and a
stored upload ends ``failed`` with that message after one attempt.
"""

from __future__ import annotations

import pytest
import sqlalchemy as sa

from kinemetric import synth
from service.core.db.models import Job
from service.core.db.repositories import ClipRepository
from service.core.settings import Settings
from tests.service.helpers import ADMIN_TOKEN
from worker.jobs import ingest
from worker.loop import Worker

CAP = 100


@pytest.fixture
def settings(database_url, tmp_path) -> Settings:
    from service.core.db.migrate import upgrade

    upgrade(database_url)
    return Settings(
        database_url=database_url,
        data_dir=tmp_path / "data",
        admin_token=ADMIN_TOKEN,
        embedded_worker=False,
        env="test",
        max_upload_bytes=1 << 20,
        max_frames=CAP,
    )


def _bvh(n_frames: int, fps: float = 30.0, seed: int = 1) -> bytes:
    return synth.generate("walk", seed=seed, n_frames=n_frames, fps=fps).to_bvh().encode()


def _files(data: bytes) -> dict:
    return {"file": ("long.bvh", data, "application/octet-stream")}


def test_the_default_cap_is_one_hour_at_30_fps():
    assert Settings().max_frames == 36_000
    assert Settings(_env_file=None, max_frames=2).max_frames == 2
    with pytest.raises(ValueError):
        Settings(max_frames=1)


def test_a_clip_over_the_cap_is_413_on_the_upload_routes(client):
    too_long = _bvh(CAP + 1)
    for route in ("/v1/search/upload", "/v1/skeleton"):
        r = client.post(route, files=_files(too_long))
        assert r.status_code == 413, (route, r.text)
        detail = r.json()["detail"]
        assert f"{CAP + 1} frames" in detail and f"at most {CAP}" in detail, detail
        assert "KINEMETRIC_MAX_FRAMES" in detail
    at_cap = _bvh(CAP, seed=2)
    assert client.post("/v1/skeleton", files=_files(at_cap)).status_code == 200
    # 120 fps: the cap counts frames after resampling to 30 fps (4 x CAP - 3 frames -> CAP)
    fast = _bvh(4 * CAP - 3, fps=120.0, seed=3)
    assert client.post("/v1/skeleton", files=_files(fast)).status_code == 200
    fast_over = _bvh(4 * CAP + 1, fps=120.0, seed=3)
    assert client.post("/v1/skeleton", files=_files(fast_over)).status_code == 413


def test_a_stored_clip_over_the_cap_fails_once_naming_the_limit(client, app, settings):
    too_long = client.post("/v1/clips", files=_files(_bvh(CAP + 1))).json()
    at_cap = client.post("/v1/clips", files=_files(_bvh(CAP, seed=2))).json()
    worker = Worker(settings, app.state.session_factory, "w1", handlers={"ingest": ingest.HANDLER})
    while worker.run_once():
        pass
    clip = client.get(f"/v1/clips/{too_long['id']}").json()
    assert clip["status"] == "failed"
    assert f"at most {CAP}" in clip["error"] and f"{CAP + 1} frames" in clip["error"]
    assert clip["error"].endswith("(KINEMETRIC_MAX_FRAMES)")
    with app.state.session_factory() as s:
        internal = ClipRepository(s).get_by_public_id(too_long["id"]).id
        job = s.scalars(sa.select(Job).where(Job.clip_id == internal)).one()
        assert (job.status, job.attempts, job.last_error) == ("failed", 1, clip["error"])
    assert client.get(f"/v1/clips/{at_cap['id']}").json()["status"] == "ready"
    r = client.post("/v1/search/upload", files=_files(_bvh(CAP, seed=4)))
    assert r.status_code == 200 and [h["clip_id"] for h in r.json()["results"]] == [at_cap["id"]]
