"""Fixtures of tests/ui/; the helpers they use live in helpers.py."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.harness import skip_or_fail
from tests.ui.helpers import (
    API_KEY,
    CHROMIUM,
    CHROMIUM_ARGS,
    SEED_CLASSES,
    SEED_PER_CLASS,
    SEED_UNLABELED,
    VIEWPORT,
    Seed,
    Server,
    _shortest,
    running_server,
    truncated_bvh,
    upload_clip,
    wait_until_done,
)


@pytest.fixture(scope="session")
def ui_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A real uvicorn serving ``create_app`` with the UI, open (no API keys)."""
    with running_server(tmp_path_factory.mktemp("ui-server")) as server:
        yield server


@pytest.fixture(scope="session")
def keyed_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A second server whose /v1 calls need ``X-API-Key: API_KEY``."""
    with running_server(
        tmp_path_factory.mktemp("keyed-server"), KINEMETRIC_API_KEYS=API_KEY
    ) as server:
        yield server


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
