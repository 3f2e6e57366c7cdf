"""``kinemetric gc``: the blob collection from the command line (SQLite and Postgres)."""

from __future__ import annotations

import os

from kinemetric.cli import main
from service.api.services.clips import ClipUpload, store_upload
from service.core.blobstore import BlobStore
from tests.service.helpers import bvh_bytes


def test_gc_removes_orphan_blobs_older_than_the_grace_and_keeps_referenced_ones(
    app, settings, capsys
):
    blobs = BlobStore(settings.blob_dir)
    with app.state.session_factory() as session:
        live, _ = store_upload(
            session, blobs, settings, ClipUpload(bvh_bytes(1), "bvh", "live", None)
        )
    old_orphan, _ = blobs.put_bytes(b"left by a crashed upload")
    young_orphan, _ = blobs.put_bytes(b"an upload still storing its files")
    an_hour_ago = os.stat(blobs.path(old_orphan)).st_mtime - 7200
    os.utime(blobs.path(old_orphan), (an_hour_ago, an_hour_ago))
    os.utime(blobs.path(live.sha256), (an_hour_ago, an_hour_ago))
    target = ["--database-url", settings.database_url, "--data-dir", str(settings.data_dir)]

    assert main(["gc", *target]) == 0
    out = capsys.readouterr().out
    assert "1 of 3 blobs removed" in out and "1 unreferenced kept" in out
    assert not blobs.exists(old_orphan)
    assert blobs.exists(young_orphan) and blobs.exists(live.sha256)

    assert main(["gc", *target, "--grace-s", "0"]) == 0
    assert "1 of 2 blobs removed" in capsys.readouterr().out
    assert not blobs.exists(young_orphan) and blobs.exists(live.sha256)


def test_gc_refuses_a_missing_database_or_blob_folder(tmp_path, capsys):
    missing = f"sqlite:///{tmp_path / 'none.db'}"
    (tmp_path / "data" / "blobs").mkdir(parents=True)
    assert main(["gc", "--database-url", missing, "--data-dir", str(tmp_path / "data")]) == 1
    assert "no SQLite database" in capsys.readouterr().err
    assert not (tmp_path / "none.db").exists()  # the check did not create it
    args = ["gc", "--database-url", missing, "--data-dir", str(tmp_path / "elsewhere")]
    assert main(args) == 1
    assert "no blob folder" in capsys.readouterr().err
    assert main(["gc", "--database-url", missing, "--grace-s", "-1"]) == 2
