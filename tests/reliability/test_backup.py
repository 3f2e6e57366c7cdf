"""``kinemetric backup`` / ``kinemetric restore``: round trips on SQLite and Postgres, and failures.

The round trip ingests real dev clips (BVH and ASF/AMC, so skeleton blobs too), trains two
models (one active, one not), backs up through the CLI, restores through the CLI into a fresh
database and data folder, moves the original data folder away, and compares every clip's row,
blob SHA-256 and raw feature bytes, every model's row, file and active flag, and search answers
under both metrics. The other tests pin what a backup refuses or detects: a missing, truncated,
corrupt or tampered archive, an unreachable database, a non-empty target without ``--force``,
and a backup taken while uploads run.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import sqlite3
import subprocess
import sys
import tarfile
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from kinemetric.client import Client
from service.api.app import create_app
from service.core.db.engine import make_engine
from service.core.db.migrate import upgrade
from service.core.settings import Settings
from service.ops.backup import MANIFEST_NAME, read_manifest
from tests.harness import PG_ADMIN_URL, synthetic_clip, upload_new
from worker.loop import Worker

pytestmark = pytest.mark.slow

ADMIN = "backup-test-admin-token-0123456789"
REPO = Path(__file__).resolve().parents[2]


def cli(*args: str, database_url: str, data_dir: Path) -> subprocess.CompletedProcess:
    env = os.environ | {"DATABASE_URL": database_url, "KINEMETRIC_DATA_DIR": str(data_dir)}
    return subprocess.run(
        [sys.executable, "-m", "kinemetric.cli", *args],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture
def kin(capsys):
    """The same commands in this process (no interpreter start-up), through kinemetric.cli.main."""
    from kinemetric.cli import main

    def run(*args: str, database_url: str, data_dir: Path) -> subprocess.CompletedProcess:
        command, *rest = args
        argv = [command, "--database-url", database_url, "--data-dir", str(data_dir), *rest]
        capsys.readouterr()
        code = main(argv)
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(argv, code, out, err)

    return run


def settings_for(url: str, data_dir: Path) -> Settings:
    return Settings(
        database_url=url, data_dir=data_dir, admin_token=ADMIN, embedded_worker=False, env="test"
    )


def pick_clips(dev_manifest: list[dict[str, str]]) -> list[dict[str, str]]:
    bvh = sorted({r["label"] for r in dev_manifest if r["format"] == "bvh"})[:3]
    amc = sorted({r["label"] for r in dev_manifest if r["format"] == "amc"})[:2]
    out = []
    for label in bvh + amc:
        out += [r for r in dev_manifest if r["label"] == label][:5]
    return out


def state(url: str, data_dir: Path) -> dict:
    """Everything a restore must give back, read straight from the database and the files."""
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            clips = conn.execute(
                sa.text(
                    "SELECT c.public_id, c.name, c.label, c.format, c.sha256, c.skeleton_sha256, "
                    "c.status, c.frames, c.fps, f.sketch, f.n_levels, f.n_frames_used "
                    "FROM clip c LEFT JOIN clip_features f ON f.clip_id = c.id ORDER BY c.id"
                )
            ).all()
            vectors = conn.execute(
                sa.text(
                    "SELECT c.public_id, v.descriptor, v.vector FROM clip_vector v "
                    "JOIN clip c ON c.id = v.clip_id ORDER BY c.id, v.descriptor"
                )
            ).all()
            models = conn.execute(
                sa.text(
                    "SELECT version, status, active, params, metrics, n_labeled, descriptor "
                    "FROM model ORDER BY version"
                )
            ).all()
            catalog = conn.execute(sa.text("SELECT version FROM catalog_state")).scalar()
            windows = conn.execute(  # each clip's window vectors (issue 16), blobs too
                sa.text(
                    "SELECT c.public_id, w.descriptor, w.windows, w.sha256, w.n_windows "
                    "FROM clip_window_set w JOIN clip c ON c.id = w.clip_id "
                    "ORDER BY c.id, w.descriptor"
                )
            ).all()
    finally:
        engine.dispose()
    blobs = {}
    shas = [sha for c in clips for sha in (c.sha256, c.skeleton_sha256)]
    for sha in shas + [w.sha256 for w in windows]:
        if sha:
            blobs[sha] = hashlib.sha256((data_dir / "blobs" / sha[:2] / sha).read_bytes())
    model_files = {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted((data_dir / "models").glob("*.npz"))
    }
    return {
        "clips": [tuple(c) for c in clips],
        "vectors": [tuple(v) for v in vectors],
        "windows": [tuple(w) for w in windows],
        "models": [
            (
                m.version,
                m.status,
                bool(m.active),
                _json(m.params),
                _json(m.metrics),
                m.n_labeled,
                m.descriptor,
            )
            for m in models
        ],
        "catalog": catalog,
        "blobs": {sha: digest.hexdigest() for sha, digest in blobs.items()},
        "model_files": model_files,
    }


def _json(value):
    return json.loads(value) if isinstance(value, str) else value


def searches(client: TestClient, clip_ids: list[str]) -> list[Any]:
    km = Client(http=client)
    return [
        km.search(clip_id, k=8, metric=metric)
        for clip_id in clip_ids
        for metric in ("learned", "euclidean")
    ]


def build_installation(
    url: str, data_dir: Path, rows: list[dict[str, str]]
) -> tuple[list, list[Any]]:
    """Ingest ``rows`` and train two models (the first active); return the clip ids, searches."""
    upgrade(url)
    settings = settings_for(url, data_dir)
    app = create_app(settings)
    with TestClient(app) as client:
        km = Client(http=client, admin_token=ADMIN)
        worker = Worker(settings, app.state.session_factory, "w-backup")
        ids = []
        for row in rows:
            clip = km.upload(row["path"], label=row["label"], skeleton=row["skeleton"] or None)
            assert not clip.get("duplicate"), clip
            ids.append(clip["id"])
        while worker.run_once():
            pass
        for rule in ("always", "never"):
            km.retrain(activate=rule)
            while worker.run_once():
                pass
        models = km.models()
        assert sorted((m["version"], m["status"], m["active"]) for m in models) == [
            (1, "ready", True),
            (2, "ready", False),
        ]
        answers = searches(client, ids[::4])
    assert all(a["model_version"] == 1 for a in answers if a["metric"] == "learned")
    return ids, answers


@pytest.mark.realdata
def test_backup_and_restore_round_trip_gives_back_every_clip_feature_model_and_answer(
    database_url, target_url, tmp_path, dev_manifest
):
    source_dir = tmp_path / "source-data"
    ids, answers = build_installation(database_url, source_dir, pick_clips(dev_manifest))
    before = state(database_url, source_dir)
    assert len(before["clips"]) == len(ids) and all(c[6] == "ready" for c in before["clips"])
    assert any(c[5] for c in before["clips"])  # AMC clips: their skeleton blobs are included
    assert set(before["model_files"]) == {"1.npz", "2.npz"}

    archive = tmp_path / "backups" / "kinemetric.tar.gz"
    archive.parent.mkdir()
    done = cli("backup", str(archive), database_url=database_url, data_dir=source_dir)
    assert done.returncode == 0, done.stderr
    assert f"backup written to {archive}" in done.stdout
    assert sorted(p.name for p in archive.parent.iterdir()) == ["kinemetric.tar.gz"]
    manifest = read_manifest(archive)
    assert manifest.counts["clip"] == len(ids) and manifest.counts["model"] == 2
    assert len(manifest.files) == len(before["blobs"]) + 2

    os.rename(source_dir, tmp_path / "moved-away")  # the restore must not lean on the original
    restored_dir = tmp_path / "restored-data"
    done = cli("restore", str(archive), database_url=target_url, data_dir=restored_dir)
    assert done.returncode == 0, done.stderr
    assert "restored" in done.stdout
    after = state(target_url, restored_dir)
    assert after == {**before, "blobs": after["blobs"]} and after["blobs"] == before["blobs"]
    assert all(sha == digest for sha, digest in after["blobs"].items())

    upgrade(target_url)  # what `kinemetric serve` does; a no-op at the same revision
    app = create_app(settings_for(target_url, restored_dir))
    with TestClient(app) as client:
        assert client.get("/v1/models/active").json()["version"] == 1
        assert searches(client, ids[::4]) == answers
        r = client.get(f"/v1/clips/{ids[0]}/file")
        assert hashlib.sha256(r.content).hexdigest() == before["clips"][0][4]

    again = cli("restore", str(archive), database_url=target_url, data_dir=restored_dir)
    assert again.returncode == 1 and "not empty" in again.stderr and "--force" in again.stderr
    forced = cli("restore", str(archive), "--force", database_url=target_url, data_dir=restored_dir)
    assert forced.returncode == 0, forced.stderr
    assert state(target_url, restored_dir) == after


# ----------------------------------------------------------------------------------- failures
@pytest.fixture
def small_installation(tmp_path, kin):
    """A SQLite installation with three ingested synthetic clips, and its backup archive."""
    url = f"sqlite:///{tmp_path / 'src.db'}"
    data_dir = tmp_path / "src-data"
    upgrade(url)
    settings = settings_for(url, data_dir)
    app = create_app(settings)
    with TestClient(app) as client:
        for i in range(3):
            upload_new(Client(http=client), *synthetic_clip(i))
        worker = Worker(settings, app.state.session_factory, "w-small")
        while worker.run_once():
            pass
    archive = tmp_path / "small.tar.gz"
    done = kin("backup", str(archive), database_url=url, data_dir=data_dir)
    assert done.returncode == 0, done.stderr
    return url, data_dir, archive


def restore_into(
    kin, tmp_path: Path, archive: Path, name: str
) -> tuple[subprocess.CompletedProcess, Path]:
    target = tmp_path / name
    done = kin(
        "restore",
        str(archive),
        database_url=f"sqlite:///{target / 'k.db'}",
        data_dir=target / "data",
    )
    return done, target


def assert_nothing_restored(target: Path) -> None:
    assert not (target / "k.db").exists()
    assert not any((target / "data").rglob("*.npz")) if (target / "data").exists() else True
    blobs = target / "data" / "blobs"
    assert not blobs.exists() or not any(p.is_file() for p in blobs.rglob("*"))


def test_restore_refuses_a_missing_truncated_or_corrupt_archive(kin, small_installation, tmp_path):
    _url, _data, archive = small_installation
    done, target = restore_into(kin, tmp_path, tmp_path / "nope.tar.gz", "t-missing")
    assert done.returncode == 1 and "not found" in done.stderr
    assert_nothing_restored(target)

    data = archive.read_bytes()
    truncated = tmp_path / "truncated.tar.gz"
    truncated.write_bytes(data[: len(data) // 2])
    done, target = restore_into(kin, tmp_path, truncated, "t-truncated")
    assert done.returncode == 1 and "kinemetric restore:" in done.stderr
    assert "truncated or corrupt" in done.stderr or "incomplete" in done.stderr
    assert "Traceback" not in done.stderr
    assert_nothing_restored(target)

    flipped = bytearray(data)
    for i in range(len(data) // 3, len(data) // 3 + 64):
        flipped[i] ^= 0xFF
    corrupt = tmp_path / "corrupt.tar.gz"
    corrupt.write_bytes(bytes(flipped))
    done, target = restore_into(kin, tmp_path, corrupt, "t-corrupt")
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
    assert_nothing_restored(target)

    not_tar = tmp_path / "not-a-backup.tar.gz"
    not_tar.write_bytes(b"hello, this is not an archive\n")
    done, target = restore_into(kin, tmp_path, not_tar, "t-not-tar")
    assert done.returncode == 1 and "not a readable backup archive" in done.stderr


def test_restore_detects_a_member_whose_hash_differs_from_the_manifest(
    kin, small_installation, tmp_path
):
    _url, _data, archive = small_installation
    tampered = tmp_path / "tampered.tar.gz"
    with tarfile.open(archive) as src, tarfile.open(tampered, "w:gz") as dst:
        changed = None
        for member in src:
            fh = src.extractfile(member)
            assert fh is not None, member.name
            content = fh.read()
            if changed is None and member.name.startswith("data/blobs/"):
                content = content.replace(b"Frame Time", b"Frame time", 1)  # same size, other hash
                changed = member.name
            info = tarfile.TarInfo(member.name)
            info.size = len(content)
            dst.addfile(info, io.BytesIO(content))
    assert changed is not None
    done, target = restore_into(kin, tmp_path, tampered, "t-tampered")
    assert done.returncode == 1 and f"{changed} is corrupt" in done.stderr
    assert_nothing_restored(target)
    verify = kin(
        "restore", "--verify-only", str(tampered), database_url="sqlite://", data_dir=tmp_path
    )
    assert verify.returncode == 1 and "is corrupt" in verify.stderr
    ok = kin("restore", "--verify-only", str(archive), database_url="sqlite://", data_dir=tmp_path)
    assert ok.returncode == 0 and "OK" in ok.stdout


def test_backup_reports_an_unreachable_database_and_leaves_no_file(kin, tmp_path):
    out = tmp_path / "out" / "b.tar.gz"
    out.parent.mkdir()
    down = "postgresql+psycopg://postgres@127.0.0.1:1/kinemetric"
    done = kin("backup", str(out), database_url=down, data_dir=tmp_path / "data")
    assert done.returncode == 1 and "cannot read the database" in done.stderr
    assert "Traceback" not in done.stderr
    missing = kin(
        "backup", str(out), database_url=f"sqlite:///{tmp_path / 'no.db'}", data_dir=tmp_path
    )
    assert missing.returncode == 1 and "no SQLite database" in missing.stderr
    assert not (tmp_path / "no.db").exists()  # the check did not create an empty database
    assert list(out.parent.iterdir()) == []


def test_backup_refuses_to_overwrite_an_archive_and_restore_refuses_a_non_empty_target(
    kin, small_installation, tmp_path
):
    url, data_dir, archive = small_installation
    size = archive.stat().st_size
    again = kin("backup", str(archive), database_url=url, data_dir=data_dir)
    assert again.returncode == 1 and "exists" in again.stderr and archive.stat().st_size == size
    into_source = kin("restore", str(archive), database_url=url, data_dir=data_dir)
    assert into_source.returncode == 1 and "not empty" in into_source.stderr
    other_db = kin(
        "restore", str(archive), database_url=f"sqlite:///{tmp_path / 'new.db'}", data_dir=data_dir
    )
    assert other_db.returncode == 1 and "already holds blobs" in other_db.stderr
    wrong_kind = kin("restore", str(archive), database_url=PG_ADMIN_URL, data_dir=tmp_path / "d")
    assert wrong_kind.returncode == 1 and "holds a sqlite database" in wrong_kind.stderr


def _restored_rows(url: str) -> dict[str, list[tuple]]:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return {
                "clips": [
                    tuple(r)
                    for r in conn.execute(sa.text("SELECT sha256, status, id, public_id FROM clip"))
                ],
                "features": [
                    r[0] for r in conn.execute(sa.text("SELECT clip_id FROM clip_features"))
                ],
                "ingest_jobs": [
                    tuple(r)
                    for r in conn.execute(
                        sa.text("SELECT clip_id, status FROM job WHERE kind = 'ingest'")
                    )
                ],
            }
    finally:
        engine.dispose()


def test_backup_taken_while_uploads_run_restores_a_consistent_installation(
    database_url, target_url, deployments, kin, tmp_path, monkeypatch
):
    """Uploads commit inside the backup's snapshot, at a point fixed by a hook (no timing)."""
    import service.ops.backup.database as backup

    d = deployments(database_url, embedded_worker=True, poll_s=0.05)
    d.start_api()
    before, during = [], []
    with d.client() as client:
        for i in range(5):
            before.append(upload_new(client, *synthetic_clip(1000 + i)))
        counts_in_snapshot = backup._counts

        def counts_then_uploads(*args, **kwargs):
            counted = counts_in_snapshot(*args, **kwargs)
            for i in range(4):  # committed (202) after the counts, before the copy
                during.append(upload_new(client, *synthetic_clip(2000 + i)))
            return counted

        monkeypatch.setattr(backup, "_counts", counts_then_uploads)
        archive = tmp_path / "live.tar.gz"
        done = kin("backup", str(archive), database_url=d.database_url, data_dir=d.data_dir)
        assert done.returncode == 0, done.stderr
    assert len(during) == 4
    target = tmp_path / "live-restored"
    done = kin("restore", str(archive), database_url=target_url, data_dir=target / "data")
    assert done.returncode == 0, done.stderr
    rows = _restored_rows(target_url)
    manifest = read_manifest(archive)
    # One snapshot: the counts, the rows and the files agree, and the clips committed after the
    # snapshot began are not in the archive at all.
    assert sorted(c[3] for c in rows["clips"]) == sorted(before)
    assert manifest.counts["clip"] == len(rows["clips"]) == 5
    assert manifest.counts["job"] == len(rows["ingest_jobs"]) == 5
    assert manifest.counts["clip_features"] == len(rows["features"])
    assert sorted(cid for cid, _ in rows["ingest_jobs"]) == sorted(c[2] for c in rows["clips"])
    for sha, status, clip_id, _ in rows["clips"]:
        blob = target / "data" / "blobs" / sha[:2] / sha
        assert hashlib.sha256(blob.read_bytes()).hexdigest() == sha
        assert (clip_id in rows["features"]) == (status == "ready")
    if target_url.startswith("sqlite"):
        conn = sqlite3.connect(sa.engine.make_url(target_url).database)
        try:
            assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        finally:
            conn.close()
    with tarfile.open(archive) as tar:
        assert tar.getmembers()[0].name == MANIFEST_NAME


def test_restore_queues_again_a_clip_the_archive_left_without_its_ingest_job(
    database_url, target_url, kin, tmp_path
):
    source = tmp_path / "src-data"
    upgrade(database_url)
    settings = settings_for(database_url, source)
    app = create_app(settings)
    with TestClient(app) as client:
        orphan = upload_new(Client(http=client), *synthetic_clip(7))
        kept = upload_new(Client(http=client), *synthetic_clip(8))
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:  # what an archive of the unfixed backup could hold
            conn.execute(
                sa.text(
                    "DELETE FROM job WHERE clip_id = (SELECT id FROM clip WHERE public_id = :p)"
                ),
                {"p": orphan},
            )
    finally:
        engine.dispose()
    archive = tmp_path / "orphan.tar.gz"
    assert kin("backup", str(archive), database_url=database_url, data_dir=source).returncode == 0
    restored = tmp_path / "restored-data"
    done = kin("restore", str(archive), database_url=target_url, data_dir=restored)
    assert done.returncode == 0, done.stderr
    assert "1 clip(s) were queued or processing without an ingest job" in done.stdout
    rows = _restored_rows(target_url)
    by_public = {c[3]: c[2] for c in rows["clips"]}
    assert sorted(rows["ingest_jobs"]) == sorted(
        [(by_public[orphan], "queued"), (by_public[kept], "queued")]
    )
    target_settings = settings_for(target_url, restored)
    app = create_app(target_settings)
    with TestClient(app) as client:
        worker = Worker(target_settings, app.state.session_factory, "w-restored")
        while worker.run_once():
            pass
        assert client.get(f"/v1/clips/{orphan}").json()["status"] == "ready"
        assert client.get(f"/v1/clips/{kept}").json()["status"] == "ready"


def _rewrite(archive: Path, out: Path, edit_manifest=None, extra: dict[str, bytes] | None = None):
    with tarfile.open(archive) as src, tarfile.open(out, "w:gz") as dst:
        for member in src:
            fh = src.extractfile(member)
            assert fh is not None, member.name
            content = fh.read()
            if member.name == MANIFEST_NAME and edit_manifest is not None:
                doc = json.loads(content)
                edit_manifest(doc)
                content = json.dumps(doc).encode()
            info = tarfile.TarInfo(member.name)
            info.size = len(content)
            dst.addfile(info, io.BytesIO(content))
        for name, content in (extra or {}).items():
            info = tarfile.TarInfo(name)
            info.size = len(content)
            dst.addfile(info, io.BytesIO(content))


def test_restore_refuses_members_outside_the_layout_or_the_manifest(
    kin, small_installation, tmp_path
):
    _url, _data, archive = small_installation

    def escape(doc):
        doc["files"][0]["path"] = "data/blobs/../../../outside"

    escaping = tmp_path / "escaping.tar.gz"
    _rewrite(archive, escaping, edit_manifest=escape)
    done, target = restore_into(kin, tmp_path, escaping, "t-escape")
    assert done.returncode == 1 and "outside the layout" in done.stderr
    assert not (tmp_path / "outside").exists()
    assert_nothing_restored(target)

    smuggled = tmp_path / "smuggled.tar.gz"
    _rewrite(archive, smuggled, extra={"data/models/9.npz": b"not in the manifest"})
    done, target = restore_into(kin, tmp_path, smuggled, "t-smuggled")
    assert done.returncode == 1 and "'data/models/9.npz' is not in the manifest" in done.stderr
    assert_nothing_restored(target)

    def newer(doc):
        doc["format_version"] = 99

    future = tmp_path / "future.tar.gz"
    _rewrite(archive, future, edit_manifest=newer)
    done, target = restore_into(kin, tmp_path, future, "t-future")
    assert done.returncode == 1 and "format version 99 is not supported" in done.stderr
