"""Helpers of the web UI tests: a real server, dev clips in it, and Debian's Chromium.

The server is uvicorn in a subprocess on a free port of 127.0.0.1, with a temporary data folder,
a SQLite database, the embedded worker and a known admin token. ``seeded`` uploads labeled dev
clips of four classes through the API and waits until they are ready. The browser is
``/usr/bin/chromium`` driven by Playwright (never a downloaded browser); without it, or without
the ``playwright`` package, the browser tests skip with the reason (and fail under ``CI=true``).

Screenshots go to each test's ``tmp_path``; set ``KINEMETRIC_UI_SCREENSHOTS=<folder>`` to get a
copy of them there too.

Shared by the tests of this folder (imported from here, never from the conftest)."""

from __future__ import annotations

import contextlib
import os
import secrets
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from kinemetric.client import Client
from tests.harness import REPO, free_port, wait_for_server

CHROMIUM = Path(os.environ.get("KINEMETRIC_CHROMIUM", "/usr/bin/chromium"))


CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-quic",
    "--no-first-run",
    "--disable-component-update",
    "--disable-sync",
]


VIEWPORT = {"width": 1440, "height": 900}


SERVER_START_S = 60.0


INGEST_TIMEOUT_S = 240.0


SEED_CLASSES = ("walk", "bow", "squat", "kick_front")


SEED_PER_CLASS = 5


SEED_UNLABELED = ("run",)  # the first clips of these classes go in without a label


@dataclass
class Server:
    """A running service: its base URL, admin token, log file and data folder."""

    url: str
    admin_token: str
    log: Path
    root: Path
    process: subprocess.Popen = field(repr=False)

    def client(self, **kwargs) -> httpx.Client:
        """An HTTP client on the server."""
        return httpx.Client(base_url=self.url, timeout=60.0, **kwargs)

    def log_tail(self, lines: int = 60) -> str:
        """The last lines of the server's log, for failure messages."""
        if not self.log.exists():
            return ""
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])


@contextlib.contextmanager
def running_server(root: Path, **settings: str) -> Iterator[Server]:
    """Run uvicorn on a free port with its data in ``root``; ``settings`` are extra env values.

    The database is migrated first; the server is stopped (terminate, then kill) on exit.
    """
    database_url = f"sqlite:///{root / 'kinemetric.db'}"
    token = "ui-test-" + secrets.token_urlsafe(24)
    env = {
        **os.environ,
        "DATABASE_URL": database_url,
        "KINEMETRIC_DATA_DIR": str(root / "data"),
        "KINEMETRIC_ADMIN_TOKEN": token,
        "KINEMETRIC_EMBEDDED_WORKER": "1",
        "KINEMETRIC_WORKER_POLL_S": "0.2",
        "KINEMETRIC_API_KEYS": "",
        "PYTHONUNBUFFERED": "1",
        **settings,
    }
    from service.core.db.migrate import upgrade

    upgrade(database_url)
    port = free_port()
    log = root / "server.log"
    with log.open("wb") as out:
        process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "uvicorn",
                "service.api.app:app",  # the real entry point: create_app(Settings()) from the env
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--log-level",
                "warning",
            ],
            cwd=REPO,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    server = Server(f"http://127.0.0.1:{port}", token, log, root, process)
    try:
        wait_for_server(server.url, process, log, timeout_s=SERVER_START_S)
        yield server
    finally:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)


API_KEY = "ui-test-key-" + "5f0c2a9e" * 3


def upload_clip(
    client: httpx.Client, row: dict[str, str], *, label: str | None
) -> dict[str, object]:
    """Upload one manifest row (with its ASF for an AMC) and return the server's ``Clip``."""
    km = Client(http=client)
    return km.upload(row["path"], label=label, skeleton=row.get("skeleton") or None)


def wait_until_done(
    client: httpx.Client, clip_ids: list[str], server: Server, timeout_s: float = INGEST_TIMEOUT_S
) -> dict[str, dict[str, object]]:
    """Poll the clips until none is queued or processing; return them by id."""
    try:
        return Client(http=client).wait_for_clips(clip_ids, timeout_s=timeout_s)
    except TimeoutError as exc:
        pytest.fail(f"{exc} after {timeout_s} s:\n{server.log_tail()}")


def _shortest(rows: list[dict[str, str]], label: str, n: int) -> list[dict[str, str]]:
    chosen = sorted((r for r in rows if r["label"] == label), key=lambda r: int(r["frames"]))
    return chosen[:n]


@dataclass
class Seed:
    """The clips put in the server before the browser tests, by id."""

    clips: dict[str, dict[str, object]]
    labels: dict[str, str]  # clip id -> label, for the labeled ones

    def ids_with_label(self, label: str) -> list[str]:
        """The ids of the seeded clips with that label."""
        return sorted(i for i, lab in self.labels.items() if lab == label)


def truncated_bvh(source: Path) -> bytes:
    """A BVH whose header is whole but whose motion stops after 3 of the frames it announces."""
    text = source.read_text(encoding="latin-1")
    header, motion = text.split("MOTION", 1)
    lines = motion.strip().splitlines()
    frame_time = next(line for line in lines if line.startswith("Frame Time"))
    data = [line for line in lines if line and line[0] in "-0123456789"][:3]
    return (header + "MOTION\nFrames: 50\n" + frame_time + "\n" + "\n".join(data) + "\n").encode()
