"""Helpers of the API tests (not fixtures): tiny clips, uploads, ready clips, models."""

from __future__ import annotations

import io
import zipfile

import numpy as np
from fastapi.testclient import TestClient

from kinemetric.features.sketch import SKETCH_LEVELS
from service.core.db.base import utcnow
from service.core.db.repositories import CatalogRepository, ClipRepository
from tests.service.poison import write_old_vector

ADMIN_TOKEN = "test-admin-token-0123456789abcdef"


N_FEATURES = 1683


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
        sketch = np.linspace(lo, hi, len(SKETCH_LEVELS))  # (n_levels, n_features), monotone
    finite = bool(np.isfinite(vgpd).all())
    with app.state.session_factory() as session, session.begin():
        repo = ClipRepository(session)
        clip = repo.get_by_public_id(clip_id)
        assert clip is not None, clip_id
        now = utcnow()
        repo.upsert_features(
            clip.id,
            vgpd=vgpd if finite else np.zeros_like(vgpd),
            sketch=sketch,
            n_frames_used=60,
            body_size_m=1.7,
            config_version="test",
            now=now,
        )
        if not finite:  # as an older version, without the finite checks, stored it
            write_old_vector(session, clip.id, vgpd)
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


def install_model(
    app,
    components: np.ndarray,
    scale: np.ndarray,
    *,
    activate: bool = True,
    descriptor: str = "vgpd@1",
) -> int:
    """Do what a finished train job does: write the model file and a ready row (and activate)."""
    from service.core.db.repositories import ModelRepository

    with app.state.session_factory() as session, session.begin():
        repo = ModelRepository(session)
        now = utcnow()
        model = repo.create(
            now=now, descriptor=descriptor, params={"n_components": int(components.shape[0])}
        )
        path = app.state.models.save(
            model.version, components=components, feature_scale=scale, descriptor=descriptor
        )
        repo.mark_ready(
            model,
            params={"n_components": int(components.shape[0])},
            metrics={"validation": {"r_precision": 0.5}},
            n_labeled=4,
            n_unlabeled=0,
            n_classes=2,
            file_path=str(path),
            now=now,
        )
        if activate and repo.activate(model, now=now):
            CatalogRepository(session).bump(now=now)
        return model.version


ASF = b"""# tiny skeleton
:version 1.10
:name tiny
:units
  mass 1.0
  length 0.45
  angle deg
:root
  order TX TY TZ RX RY RZ
  axis XYZ
  position 0 0 0
  orientation 0 0 0
:bonedata
  begin
    id 1
    name lfemur
    direction 0 -1 0
    length 7
    axis 0 0 0 XYZ
    dof rx ry rz
  end
:hierarchy
  begin
    root lfemur
  end
"""


AMC = b""":FULLY-SPECIFIED
:DEGREES
1
root 0 0 0 0 0 0
lfemur 0 0 0
2
root 0 0 0 0 0 0
lfemur 10 0 0
"""


def amc_bytes(tag: int) -> bytes:
    return AMC.replace(b"lfemur 10", f"lfemur {10 + tag}".encode())
