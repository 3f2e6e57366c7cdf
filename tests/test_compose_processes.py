"""docker-compose.yml's layout without Docker: migrate once, 2 API processes, 2 workers, Postgres.

The same commands the compose services run (``alembic upgrade head``, ``kinemetric serve`` with
``KINEMETRIC_EMBEDDED_WORKER=0``, ``kinemetric worker``) on one fresh Postgres database; clips are
uploaded through both API processes, training is asked of one and followed on the other, and both
answer searches under the same model.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest

from kinemetric.client import Client
from kinemetric.synth import generate
from tests.harness import REPO, free_port, stop_process, wait_for_server

pytestmark = [pytest.mark.postgres, pytest.mark.slow, pytest.mark.timeout(900)]

ADMIN = "compose-test-admin-token-0123456789"
KINDS = ("walk", "squat", "wave", "jump")


def _spawn(cmd: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    with log.open("w") as out:
        return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)


@pytest.fixture
def layout(postgres_url: str, tmp_path: Path) -> Iterator[list[str]]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("KINEMETRIC_")}
    env |= {
        "DATABASE_URL": postgres_url,
        "KINEMETRIC_DATA_DIR": str(tmp_path / "data"),
        "KINEMETRIC_ENV": "prod",
        "KINEMETRIC_ADMIN_TOKEN": ADMIN,
        "KINEMETRIC_EMBEDDED_WORKER": "0",
        "KINEMETRIC_WORKER_POLL_S": "0.2",
    }
    migrate = subprocess.run(
        [sys.executable, "-m", "alembic", "upgrade", "head"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert migrate.returncode == 0, migrate.stderr  # the one-shot `migrate` service
    urls, apis = [], []
    with ExitStack() as stack:
        for i in range(2):
            port = free_port()
            cmd = [sys.executable, "-m", "kinemetric.cli", "serve", "--port", str(port)]
            proc = _spawn(cmd + ["--log-level", "warning"], env, tmp_path / f"api{i}.log")
            stack.callback(stop_process, proc, timeout_s=30, sig=signal.SIGINT)
            urls.append(f"http://127.0.0.1:{port}")
            apis.append(proc)
        for i in range(2):
            cmd = [sys.executable, "-m", "kinemetric.cli", "worker"]
            worker = _spawn(cmd, env, tmp_path / f"worker{i}.log")
            stack.callback(stop_process, worker, timeout_s=30, sig=signal.SIGINT)
        for i, url in enumerate(urls):  # four processes start at once, on 2 cores
            wait_for_server(url, apis[i], tmp_path / f"api{i}.log", timeout_s=240)
        yield urls


def test_upload_retrain_search_through_two_api_processes_and_two_workers(layout, tmp_path):
    a, b = (Client(url, admin_token=ADMIN) for url in layout)
    with a, b:
        assert a.ready()["status"] == "ready" and b.ready()["status"] == "ready"
        ids = []
        for n, (kind, seed) in enumerate((k, s) for k in KINDS for s in range(3)):
            path = tmp_path / f"{kind}_{seed}.bvh"
            path.write_text(generate(kind, seed=seed, n_frames=40).to_bvh())
            ids.append((a if n % 2 else b).upload(path, label=kind)["id"])
        final = b.wait_for_clips(ids, timeout_s=240)
        assert {c["status"] for c in final.values()} == {"ready"}
        assert len(a.jobs(kind="ingest", status="done", limit=100)) == len(ids)  # one queue
        job = b.wait_for_job(a.retrain(activate="always")["job_id"], timeout_s=280)
        assert job["status"] == "done", job
        answers = [client.search(ids[0], k=3) for client in (a, b)]
        assert [x["model_version"] for x in answers] == [1, 1]
        assert [x["metric"] for x in answers] == ["learned", "learned"]
        assert answers[0]["results"] == answers[1]["results"]
