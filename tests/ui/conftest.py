"""Fixtures of the web UI tests: a real server, dev clips in it, and Debian's Chromium.

The server is uvicorn in a subprocess on a free port of 127.0.0.1, with a temporary data folder,
a SQLite database, the embedded worker and a known admin token. ``seeded`` uploads labeled dev
clips of four classes through the API and waits until they are ready. The browser is
``/usr/bin/chromium`` driven by Playwright (never a downloaded browser); without it, or without
the ``playwright`` package, the browser tests skip with the reason (and fail under ``CI=true``).

Screenshots go to each test's ``tmp_path``; set ``KINEMETRIC_UI_SCREENSHOTS=<folder>`` to get a
copy of them there too.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from kinemetric.client import Client
from tests.harness import REPO, free_port, skip_or_fail, wait_for_server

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


@pytest.fixture(scope="session")
def ui_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A real uvicorn serving ``create_app`` with the UI, open (no API keys)."""
    with running_server(tmp_path_factory.mktemp("ui-server")) as server:
        yield server


API_KEY = "ui-test-key-" + "5f0c2a9e" * 3


@pytest.fixture(scope="session")
def keyed_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A second server whose /v1 calls need ``X-API-Key: API_KEY``."""
    with running_server(
        tmp_path_factory.mktemp("keyed-server"), KINEMETRIC_API_KEYS=API_KEY
    ) as server:
        yield server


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


@pytest.fixture(scope="session")
def seeded(ui_server: Server, dev_manifest: list[dict[str, str]]) -> Seed:
    """Twenty labeled dev clips of four classes (BVH and AMC) and one unlabeled, all ready."""
    labels: dict[str, str] = {}
    ids: list[str] = []
    with ui_server.client() as client:
        for label in SEED_CLASSES:
            for row in _shortest(dev_manifest, label, SEED_PER_CLASS):
                clip = upload_clip(client, row, label=label)
                ids.append(str(clip["id"]))
                labels[str(clip["id"])] = label
        for label in SEED_UNLABELED:
            (row,) = _shortest(dev_manifest, label, 1)
            ids.append(str(upload_clip(client, row, label=None)["id"]))
        clips = wait_until_done(client, ids, ui_server)
    failed = {i: c["error"] for i, c in clips.items() if c["status"] != "ready"}
    assert not failed, f"seed clips failed to ingest: {failed}"
    return Seed(clips, labels)


def truncated_bvh(source: Path) -> bytes:
    """A BVH whose header is whole but whose motion stops after 3 of the frames it announces."""
    text = source.read_text(encoding="latin-1")
    header, motion = text.split("MOTION", 1)
    lines = motion.strip().splitlines()
    frame_time = next(line for line in lines if line.startswith("Frame Time"))
    data = [line for line in lines if line and line[0] in "-0123456789"][:3]
    return (header + "MOTION\nFrames: 50\n" + frame_time + "\n" + "\n".join(data) + "\n").encode()


@pytest.fixture(scope="session")
def failed_clip(ui_server: Server, dev_manifest: list[dict[str, str]]) -> dict:
    """A clip whose file sniffs as BVH but does not parse: ingestion marks it failed."""
    source = Path(next(r["path"] for r in dev_manifest if r["label"] == "bye"))
    with ui_server.client() as client:
        response = client.post(
            "/v1/clips",
            files={"file": ("broken_bye.bvh", truncated_bvh(source), "application/octet-stream")},
            data={"label": "bye"},
        )
        assert response.status_code == 202, response.text
        clip_id = response.json()["id"]
        clip = wait_until_done(client, [clip_id], ui_server)[clip_id]
    assert clip["status"] == "failed", clip
    return clip


@pytest.fixture(scope="session")
def playwright_driver() -> Iterator[object]:
    """The Playwright driver, or a skip (a failure under CI) when it or Chromium is missing."""
    if not CHROMIUM.is_file():
        skip_or_fail(f"Chromium not found at {CHROMIUM} (install it with .ci/browser-deps.sh)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        skip_or_fail("the playwright package is not installed (pip install -e '.[dev]')")
    with sync_playwright() as driver:
        yield driver


@pytest.fixture(scope="session")
def browser_context(playwright_driver, tmp_path_factory: pytest.TempPathFactory) -> Iterator:
    """Debian's Chromium, headless, with a fresh profile folder for the session."""
    profile = tmp_path_factory.mktemp("chromium-profile")
    context = playwright_driver.chromium.launch_persistent_context(
        str(profile),
        executable_path=str(CHROMIUM),
        headless=True,
        args=CHROMIUM_ARGS,
        viewport=VIEWPORT,
        device_scale_factor=1,
        locale="en-US",
        timezone_id="UTC",
    )
    context.set_default_timeout(20_000)
    try:
        yield context
    finally:
        context.close()


@pytest.fixture
def page(browser_context) -> Iterator:
    """A new tab (so sessionStorage starts empty) that fails the test on a JavaScript error."""
    tab = browser_context.new_page()
    errors: list[str] = []
    tab.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        yield tab
    finally:
        tab.close()
    assert not errors, f"JavaScript errors on the page: {errors}"


@pytest.fixture
def shots(tmp_path: Path, request: pytest.FixtureRequest):
    """``shots(page, name)`` saves a full-page screenshot in tmp_path (and the copy folder)."""
    copy_to = os.environ.get("KINEMETRIC_UI_SCREENSHOTS")

    def take(tab, name: str, *, full_page: bool = True) -> Path:
        path = tmp_path / f"{name}.png"
        tab.screenshot(path=str(path), full_page=full_page)
        if copy_to:
            Path(copy_to).mkdir(parents=True, exist_ok=True)
            shutil.copy(path, Path(copy_to) / path.name)
        return path

    return take
