"""Fixtures of the API tests: a migrated database, an app on it, a client, ready clips."""

from __future__ import annotations

import io
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.db.base import utcnow
from service.db.migrate import upgrade
from service.db.repositories import CatalogRepository, ClipRepository
from service.settings import Settings

ADMIN_TOKEN = "test-admin-token-0123456789abcdef"
N_FEATURES = 1683
N_LEVELS = 5

TINY_BVH = b"""HIERARCHY
ROOT Hips
{
  OFFSET 0.0 0.0 0.0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0.0 10.0 0.0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0.0 10.0 0.0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.033333
0 90 0 0 0 0 0 0 0
0 91 0 0 0 0 0 0 0
"""


def bvh_bytes(tag: int) -> bytes:
    """A tiny BVH whose bytes (and hash) differ per ``tag``."""
    return TINY_BVH.replace(b"0 91 0", f"0 {91 + tag} 0".encode())


@pytest.fixture
def settings(database_url: str, tmp_path: Path) -> Settings:
    upgrade(database_url)
    return Settings(
        database_url=database_url,
        data_dir=tmp_path / "data",
        admin_token=ADMIN_TOKEN,
        embedded_worker=False,
        env="test",
        max_upload_bytes=1 << 20,
    )


@pytest.fixture
def app(settings: Settings):
    return create_app(settings)


@pytest.fixture
def client(app) -> Iterator[TestClient]:
    with TestClient(app) as c:
        yield c


@pytest.fixture
def admin() -> dict[str, str]:
    return {"Authorization": f"Bearer {ADMIN_TOKEN}"}


def upload(client: TestClient, data: bytes, filename: str = "clip.bvh", **fields):
    files = {"file": (filename, data, "application/octet-stream")}
    if "skeleton" in fields:
        files["skeleton"] = ("skel.asf", fields.pop("skeleton"), "application/octet-stream")
    return client.post("/v1/clips", files=files, data=fields)


def make_ready(app, clip_id: str, vgpd: np.ndarray, sketch: np.ndarray | None = None) -> None:
    """Do what the ingest job does for a clip: store features, mark ready, bump the catalog."""
    if sketch is None:
        lo = np.zeros(N_FEATURES, dtype=np.float32)
        hi = np.sqrt(np.maximum(vgpd, 0)).astype(np.float32) * 4 + 1.0
        sketch = np.linspace(lo, hi, N_LEVELS)
    with app.state.session_factory() as session, session.begin():
        repo = ClipRepository(session)
        clip = repo.get_by_public_id(clip_id)
        now = utcnow()
        repo.upsert_features(
            clip.id,
            vgpd=vgpd,
            sketch=sketch,
            n_frames_used=60,
            body_size_m=1.7,
            config_version="test",
            now=now,
        )
        repo.mark_ready(
            clip,
            frames=60,
            fps=30.0,
            duration_s=2.0,
            skeleton={"source_joints": 3, "mapped": {"root": "Hips"}},
            now=now,
        )
        CatalogRepository(session).bump(now=now)


def make_zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()
