"""A zip upload killed midway leaves no clip: ``kill -9`` of the API while it stores a big zip.

Before, each clip of a zip was committed on its own: a kill 14 s into a 1,500-AMC zip left 648
clips behind. Now the blobs are stored first and every clip and job is inserted in one
transaction, so a kill before the commit leaves only blobs, which ``POST /v1/admin/blobs/gc``
(or ``kinemetric gc``) removes.
"""

from __future__ import annotations

import io
import threading
import zipfile

import httpx
import pytest

from tests.harness import wait_for
from tests.reliability.test_crash import rows, scan_blobs, upload_small
from tests.service.helpers import ASF, amc_bytes

pytestmark = pytest.mark.slow

N_AMC = 1500


def _big_zip() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("s.asf", ASF)
        for i in range(N_AMC):
            zf.writestr(f"m{i:04d}.amc", amc_bytes(i))
    return buf.getvalue()


def _n_blob_files(d) -> int:
    return sum(1 for p in (d.data_dir / "blobs").glob("??/*"))


def test_api_killed_while_storing_a_big_zip_leaves_no_clip_and_gc_removes_its_blobs(
    database_url, deployments
):
    d = deployments(database_url, env={"KINEMETRIC_MAX_CLIPS_PER_UPLOAD": str(N_AMC)})
    api = d.start_api()
    archive = _big_zip()
    accepted: list[str] = []
    outcome: list[object] = []

    def send() -> None:
        try:
            r = httpx.post(
                f"{d.base_url}/v1/clips", files={"file": ("big.zip", archive)}, timeout=300
            )
            outcome.append(r.status_code)
        except httpx.TransportError as exc:
            outcome.append(exc)

    with d.client(timeout_s=120) as client:
        upload_small(client, 0, 2, accepted)
        before = _n_blob_files(d)
        thread = threading.Thread(target=send)
        thread.start()
        try:
            # Well into storing the zip's blobs, and far from its last one.
            wait_for(
                lambda: _n_blob_files(d) >= before + 100,
                timeout_s=120,
                what="the zip's blobs to be stored",
            )
            api.kill()
        finally:
            thread.join(timeout=60)
        n_orphans = _n_blob_files(d) - before
        assert len(outcome) == 1 and isinstance(outcome[0], httpx.TransportError), outcome
        assert 100 <= n_orphans < N_AMC  # killed midway through the blobs
        live = rows(database_url, "SELECT public_id FROM clip WHERE deleted_at IS NULL")
        assert sorted(c for (c,) in live) == sorted(accepted)  # not one clip of the zip
        assert rows(database_url, "SELECT count(*) FROM job") == [(len(accepted),)]

        d.start_api()
        assert client.collect_blobs(grace_s=0)["deleted"] == n_orphans
        shas = {sha for (sha,) in rows(database_url, "SELECT sha256 FROM clip")}
        scan_blobs(d.data_dir / "blobs", shas)
        assert _n_blob_files(d) == len(accepted)
        assert sorted(c["id"] for c in client.clips()) == sorted(accepted)
