"""``/docs`` and ``/redoc`` render in a browser with the network cut: no CDN is needed.

Every request the page makes to a host other than the server is aborted and recorded; the
pages must render the API anyway, and must not even try to reach out (the pages'
Content-Security-Policy keeps ReDoc from asking for its CDN logo).
"""

from __future__ import annotations

from urllib.parse import urlsplit

import pytest

from tests.ui.helpers import Server

pytestmark = [pytest.mark.slow]


@pytest.fixture
def offline(page, ui_server: Server):
    """The tab, with every request that leaves the server aborted; yields the aborted URLs."""
    local = urlsplit(ui_server.url).netloc
    left: list[str] = []

    def cut(route):
        if urlsplit(route.request.url).netloc == local:
            route.continue_()
        else:
            left.append(route.request.url)
            route.abort("internetdisconnected")

    page.route("**/*", cut)
    yield page, left


def test_swagger_ui_renders_offline(offline, ui_server: Server):
    page, left = offline
    page.goto(f"{ui_server.url}/docs")
    page.wait_for_selector(".swagger-ui .info .title", timeout=20_000)
    assert "Kinemetric" in page.inner_text(".swagger-ui .info .title")
    page.wait_for_selector(".opblock", timeout=20_000)
    paths = page.locator(".opblock-summary-path").all_inner_texts()
    assert any("/v1/search" in p for p in paths) and any("/v1/clips" in p for p in paths)
    assert left == []


def test_redoc_renders_offline(offline, ui_server: Server):
    page, left = offline
    page.goto(f"{ui_server.url}/redoc")
    page.wait_for_selector("h1", timeout=30_000)
    assert "Kinemetric" in page.inner_text("h1")
    page.get_by_text("/v1/search", exact=False).first.wait_for(state="attached", timeout=20_000)
    assert left == []


def test_the_ui_links_to_the_local_docs(offline, ui_server: Server):
    page, left = offline
    page.goto(f"{ui_server.url}/ui/")
    page.get_by_role("link", name="HTTP API").click()
    page.wait_for_selector(".swagger-ui .info .title", timeout=20_000)
    assert urlsplit(page.url).path == "/docs"
    assert left == []
