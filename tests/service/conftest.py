"""Fixtures of the API tests: a migrated database, an app on it, a client, ready clips."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.core.db.migrate import upgrade
from service.core.settings import Settings
from tests.service.helpers import (
    ADMIN_TOKEN,
    N_FEATURES,
    bvh_bytes,
    make_ready,
    upload,
)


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
        descriptor="vgpd",  # the tests store hand-made VGPD vectors (make_ready)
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


@pytest.fixture
def ready_clips(client, app):
    """Six ready clips in two labels with known VGPD vectors; returns (ids, vgpd, labels)."""
    rng = np.random.default_rng(7)
    vgpd = rng.random((6, N_FEATURES))
    labels = ["walk", "walk", "walk", "run", "run", None]
    ids = []
    for i, lab in enumerate(labels):
        fields = {"label": lab} if lab else {}
        clip = upload(client, bvh_bytes(100 + i), filename=f"c{i}.bvh", **fields).json()
        make_ready(app, clip["id"], vgpd[i])
        ids.append(clip["id"])
    return ids, vgpd, labels
