"""Through a real server: ``kinemetric serve`` (uvicorn, embedded worker) on 127.0.0.1.

One process serves the whole module: ``kinemetric import`` uploads a folder of synthetic clips
(then again, to show it resumes), the embedded worker ingests them, and searches, limits and
shutdown are checked over real HTTP.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from kinemetric.synth import generate
from service.api.cli import collect_items, import_items
from tests.harness import free_port, stop_process, wait_for_server

ADMIN = "uvicorn-test-admin-token-0123456789"
LIMIT = 200_000


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("serve")
    port = free_port()
    env = os.environ | {
        "DATABASE_URL": f"sqlite:///{tmp / 'k.db'}",
        "KINEMETRIC_DATA_DIR": str(tmp / "data"),
        "KINEMETRIC_ADMIN_TOKEN": ADMIN,
        "KINEMETRIC_MAX_UPLOAD_BYTES": str(LIMIT),
        "KINEMETRIC_WORKER_POLL_S": "0.1",
    }
    cmd = [sys.executable, "-m", "kinemetric.cli", "serve", "--port", str(port)]
    cmd += ["--log-level", "warning"]
    log = (tmp / "server.log").open("w+")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_for_server(base, proc, tmp / "server.log", timeout_s=60)
        yield base, proc, tmp
    finally:
        stop_process(proc, timeout_s=20, sig=signal.SIGINT)
        log.close()


def _clips_folder(root: Path) -> Path:
    folder = root / "clips"
    for kind in ("walk", "squat", "wave"):
        (folder / kind).mkdir(parents=True, exist_ok=True)
        for seed in range(3):
            bvh = generate(kind, seed=seed, n_frames=45).to_bvh()
            (folder / kind / f"{kind}_{seed}.bvh").write_text(bvh)
    (folder / "README.txt").write_text("not a clip")
    return folder


def test_serve_prints_where_things_are(server):
    base, _proc, tmp = server
    text = (tmp / "server.log").read_text()
    assert f"Kinemetric API on {base}" in text
    assert f"{base}/docs" in text and "KINEMETRIC_ADMIN_TOKEN" in text
    assert "embedded" in text
    assert httpx.get(f"{base}/readyz").status_code == 200
    assert httpx.get(f"{base}/docs").status_code == 200


def test_import_ingest_and_search_over_http(server):
    base, _proc, tmp = server
    items = collect_items(_clips_folder(tmp), label_from_folder=True)
    assert len(items) == 9 and {i.label for i in items} == {"walk", "squat", "wave"}
    first = import_items(items, url=base, wait=True, progress=False, jobs=3)
    assert (first.uploaded, first.skipped, first.failed, first.ingest_failed) == (9, 0, [], [])
    again = import_items(items, url=base, progress=False)
    assert (again.uploaded, again.skipped, again.failed) == (0, 9, [])
    clips = httpx.get(f"{base}/v1/clips", params={"label": "squat"}).json()["items"]
    assert len(clips) == 3 and all(c["status"] == "ready" for c in clips)
    r = httpx.post(f"{base}/v1/search", json={"clip_id": clips[0]["id"], "k": 8})
    assert r.status_code == 200
    body = r.json()
    assert body["metric"] == "euclidean" and body["model_version"] is None
    assert len(body["results"]) == 8
    metrics = httpx.get(f"{base}/metrics").text
    assert "kinemetric_index_size 9.0" in metrics
    assert 'kinemetric_jobs{kind="ingest",status="done"} 9.0' in metrics


def test_chunked_upload_over_the_limit_gets_413_over_http(server):
    base, _proc, _tmp = server
    boundary = "bnd"
    before = httpx.get(f"{base}/v1/clips").json()["items"]

    def body():
        yield (
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="x.bvh"\r\n\r\n'
        ).encode()
        for _ in range(LIMIT // 8192 + 8):
            yield b"0" * 8192
        yield f"\r\n--{boundary}--\r\n".encode()

    try:
        r = httpx.post(
            f"{base}/v1/clips",
            content=body(),
            headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
        )
    except httpx.RemoteProtocolError:  # the server may close before the client stops sending
        status = None
    else:
        status = r.status_code
    assert status in (413, None)
    assert httpx.get(f"{base}/v1/clips").json()["items"] == before  # nothing was stored


def test_chunked_json_body_over_the_limit_gets_413_over_http(server):
    """No Content-Length: the JSON limit (1 MiB by default) is counted as the body arrives."""
    base, _proc, _tmp = server

    def body():
        yield b'{"clip_id": "c_'
        for _ in range(300):  # 2.4 MB of id
            yield b"a" * 8192
        yield b'"}'

    try:
        r = httpx.post(
            f"{base}/v1/search", content=body(), headers={"Content-Type": "application/json"}
        )
    except httpx.RemoteProtocolError:  # the server may close before the client stops sending
        status, detail = None, ""
    else:
        status, detail = r.status_code, r.json()["detail"]
        assert len(r.content) < 400  # the id is not echoed
    assert status in (413, None)
    if status == 413:
        assert "1048576 bytes" in detail and "KINEMETRIC_MAX_JSON_BYTES" in detail
    assert httpx.get(f"{base}/healthz").status_code == 200


def test_server_stops_cleanly_on_sigint(server):
    base, proc, tmp = server
    assert httpx.get(f"{base}/healthz").status_code == 200
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) == 0
    assert "Traceback" not in (tmp / "server.log").read_text()
