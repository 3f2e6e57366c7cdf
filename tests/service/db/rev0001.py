"""A database made by the code of an older version itself (main before descriptors), for upgrades.

:func:`build_old_database` exports that code from git (:data:`OLD_VERSIONS`: the last commit of
main at schema revision 0001, and main at revision 0003 just before per-descriptor vectors, the
version a deployment upgrades from today) into a temporary folder and runs it in a subprocess: it
migrates the database, uploads synthetic clips through its API, ingests them with its worker,
trains and activates a model with its train job, fails one clip and deletes another, and records
the answers of its searches. The upgrade tests then run today's code on the same database.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

from tests.harness import REPO, skip_or_fail

#: main at the last commit whose schema is revision 0001 (before per-descriptor vectors).
REV0001_COMMIT = "e9271e4dc760e7b7cdc3dc2043d72261ece1bb74"
#: main at schema revision 0003 just before per-descriptor vectors (it stores VGPD only).
REV0003_COMMIT = "1c9b162a86ea9179bdaaeb6e06f09c99770a2a7d"
#: Schema revision -> the commit of main whose code makes a database at it.
OLD_VERSIONS = {"0001": REV0001_COMMIT, "0003_zips_fair_ingest": REV0003_COMMIT}
ADMIN_TOKEN = "rev0001-admin-token-0123456789ab"

_SCRIPT = r"""
import json, sys
from pathlib import Path

from fastapi.testclient import TestClient

import service
from kinemetric import synth
from service.app import create_app
from service.db.migrate import upgrade, current_revision
from service.settings import Settings
from worker.jobs import ingest
from worker.jobs.train import TrainHandler
from worker.loop import Worker

url, data_dir, token, out_path = sys.argv[1], Path(sys.argv[2]), sys.argv[3], sys.argv[4]
upgrade(url)
settings = Settings(database_url=url, data_dir=data_dir, admin_token=token, embedded_worker=False)
app = create_app(settings)
auth = {"Authorization": f"Bearer {token}"}
handlers = {
    "ingest": ingest.HANDLER,
    "train": TrainHandler(grid=[{"beta_g": 0.3, "beta_sr": 0.03}]),
}
worker = Worker(settings, session_factory=app.state.session_factory, worker_id="rev0001",
                handlers=handlers)
out = {"code": service.__file__, "revision": None, "ids": [], "searches": {}}
with TestClient(app) as client:
    motions = synth.generate_dataset(4, kinds=("walk", "jump", "wave"), seed=3, n_frames=40)
    for i, m in enumerate(motions):
        fields = {"label": m.kind} if i % 4 != 3 else {}
        files = {"file": (f"{m.kind}_{i}.bvh", m.to_bvh().encode(), "application/octet-stream")}
        r = client.post("/v1/clips", files=files, data=fields)
        assert r.status_code == 202, r.text
        out["ids"].append(r.json()["id"])
    text = motions[0].to_bvh().splitlines()
    broken = "\n".join(text[:-5] + ["0.0 1.0 oops"] + text[-4:]).encode()
    r = client.post("/v1/clips", files={"file": ("broken.bvh", broken, "application/octet-stream")})
    assert r.status_code == 202, r.text
    out["failed"] = r.json()["id"]
    while worker.run_once():
        pass
    r = client.delete(f"/v1/clips/{out['ids'][-1]}")
    assert r.status_code == 204, r.text
    out["deleted"] = out["ids"].pop()
    r = client.post("/v1/admin/retrain", json={"activate": "always"}, headers=auth)
    assert r.status_code == 202, r.text
    out["train_job"], out["model_version"] = r.json()["job_id"], r.json()["model_version"]
    while worker.run_once():
        pass
    active = client.get("/v1/models/active").json()
    assert active["version"] == out["model_version"], active
    for clip_id in out["ids"]:
        for metric in ("learned", "euclidean"):
            body = client.post(
                "/v1/search", json={"clip_id": clip_id, "k": 5, "metric": metric}
            ).json()
            out["searches"][f"{clip_id}/{metric}"] = body
out["revision"] = current_revision(url)
Path(out_path).write_text(json.dumps(out))
"""


def build_rev0001_database(url: str, data_dir: Path) -> dict:
    """Fill the empty database at ``url`` with the code of revision 0001 (see below)."""
    return build_old_database(url, data_dir, "0001")


def build_old_database(url: str, data_dir: Path, revision: str) -> dict:
    """Fill the empty database at ``url`` (and ``data_dir``) with the code of ``revision``.

    Parameters
    ----------
    url : str
        An empty database (SQLite file or Postgres).
    data_dir : Path
        The service's data folder for that code (blobs, models).
    revision : str
        A key of :data:`OLD_VERSIONS`: the schema revision that code migrates to.

    Returns
    -------
    dict
        ``ids`` (the live ready clips), ``failed``, ``deleted`` (public ids), ``model_version``,
        ``train_job`` and ``searches`` (``"<clip id>/<metric>"`` -> the answer of that code).
    """
    commit = OLD_VERSIONS[revision]
    git = shutil.which("git")
    if git is None or not (REPO / ".git").exists():
        skip_or_fail(f"git or the repository history is not available to export {revision}")
    with tempfile.TemporaryDirectory(prefix=f"kinemetric-rev{revision[:4]}-") as tmp:
        tree = Path(tmp) / "tree"
        tree.mkdir()
        archive = Path(tmp) / "old.tar"
        done = subprocess.run(
            [git, "-C", str(REPO), "archive", "--format=tar", "-o", str(archive), commit]
            + ["kinemetric", "service", "worker", "migrations", "alembic.ini"],
            capture_output=True,
            text=True,
            check=False,
        )
        if done.returncode != 0:
            skip_or_fail(f"cannot export {commit[:12]} from git: {done.stderr.strip()}")
        with tarfile.open(archive) as tar:
            tar.extractall(tree, filter="data")
        out_path = Path(tmp) / "out.json"
        env = {**os.environ, "PYTHONPATH": str(tree)}
        env.pop("DATABASE_URL", None)
        run = subprocess.run(
            [sys.executable, "-c", _SCRIPT, url, str(data_dir), ADMIN_TOKEN, str(out_path)],
            cwd=tree,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
            check=False,
        )
        assert run.returncode == 0, f"revision {revision} code failed:\n{run.stderr[-4000:]}"
        out = json.loads(out_path.read_text())
        assert out["code"].startswith(str(tree)), f"ran the wrong code: {out['code']}"
        assert out["revision"] == revision
        return out
