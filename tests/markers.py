"""Markers by resource: `make test-fast` deselects browser, postgres, server and slow tests.

The first three are put on by what a test uses, so a new test cannot forget them: the Postgres
fixture (``postgres_server``, which every Postgres database fixture requests), the Playwright
fixtures (``browser``), and any test or fixture of it whose source starts long-lived processes
(``server``). A test that starts them through a helper of another module carries the mark itself.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterable
from typing import Any

import pytest

#: Calls that start a long-lived process (a server, workers).
SERVER_CALLS = (
    "subprocess.Popen(",
    "Deployment(",
    "running_server(",
    "wait_healthy(",
    "wait_for_server(",
)
BROWSER_FIXTURES = frozenset({"playwright_driver", "browser_context", "page"})
POSTGRES_FIXTURE = "postgres_server"


def starts_processes(func: Callable[..., Any]) -> bool:
    """Whether the source of ``func`` calls one of :data:`SERVER_CALLS`."""
    try:
        source = inspect.getsource(func)
    except (OSError, TypeError):
        return False
    return any(call in source for call in SERVER_CALLS)


def mark_by_resources(items: Iterable[pytest.Item]) -> None:
    """Add the ``postgres``, ``browser`` and ``server`` markers to the collected ``items``."""
    for item in items:
        names = set(getattr(item, "fixturenames", ()))
        if POSTGRES_FIXTURE in names:
            item.add_marker(pytest.mark.postgres)
        if names & BROWSER_FIXTURES:
            item.add_marker(pytest.mark.browser)
        defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
        funcs = [getattr(item, "function", None)]
        funcs += [d.func for fixture_defs in defs.values() for d in fixture_defs]
        if any(starts_processes(f) for f in funcs if f is not None):
            item.add_marker(pytest.mark.server)
