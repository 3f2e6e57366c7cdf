"""tests/markers.py puts the resource markers that `make test-fast` deselects."""

from __future__ import annotations

import subprocess
from types import SimpleNamespace

from tests.markers import mark_by_resources


class FakeItem:
    def __init__(self, function, fixtures=(), fixture_funcs=()):
        self.function = function
        self.fixturenames = list(fixtures)
        defs = {f.__name__: [SimpleNamespace(func=f)] for f in fixture_funcs}
        self._fixtureinfo = SimpleNamespace(name2fixturedefs=defs)
        self.marks = set()

    def add_marker(self, mark):
        self.marks.add(mark.name)


def _plain_test(tmp_path):
    assert tmp_path


def _spawning_fixture():
    return subprocess.Popen(["true"])


def _spawning_test():
    subprocess.Popen(["true"]).wait()


def test_a_test_of_plain_fixtures_gets_no_resource_marker():
    item = FakeItem(_plain_test, ["tmp_path", "settings"])
    mark_by_resources([item])
    assert item.marks == set()


def test_postgres_browser_and_server_follow_the_fixtures_and_the_calls():
    pg = FakeItem(_plain_test, ["database_url", "postgres_url", "postgres_server"])
    browser = FakeItem(_plain_test, ["page", "browser_context", "playwright_driver"])
    via_fixture = FakeItem(_plain_test, ["served"], fixture_funcs=[_spawning_fixture])
    direct = FakeItem(_spawning_test)
    mark_by_resources([pg, browser, via_fixture, direct])
    assert pg.marks == {"postgres"}
    assert browser.marks == {"browser"}
    assert via_fixture.marks == {"server"} and direct.marks == {"server"}
