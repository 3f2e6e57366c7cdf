"""Which way the test and benchmark code imports (issue 11 item 3).

``tests/harness.py`` is the one module that spawns servers and makes Postgres databases for the
tests and the benchmarks: ``bench/`` may import it, it never imports ``bench/``. Tests take their
helpers from ``tests/harness.py`` or a ``helpers`` module, never from ``bench/`` and never from
a ``conftest`` module. The two tests that run a benchmark's own code in CI
(``BENCH_TESTS``) are the declared exceptions.
"""

from __future__ import annotations

import ast
from pathlib import Path

from tests.harness import REPO

#: Tests of a benchmark: each runs that benchmark's code (a smaller size) and checks its results.
BENCH_TESTS = {
    "tests/reliability/test_memory.py": {"bench.memory"},
    "tests/reliability/test_load_smoke.py": {"bench.load"},
}


def _imports(path: Path) -> list[tuple[int, str]]:
    """``(line, absolute module)`` of every import in ``path`` (relative ones resolved)."""
    package = ".".join(path.relative_to(REPO).with_suffix("").parts[:-1])
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[: len(package.split(".")) - node.level + 1]
            prefix = ".".join(base) if node.level else ""
            module = ".".join(p for p in (prefix, node.module or "") if p)
            found.append((node.lineno, module))
    return found


def _python_files(folder: str) -> list[Path]:
    return sorted((REPO / folder).rglob("*.py"))


def test_tests_do_not_import_bench_except_the_tests_of_a_benchmark():
    bad = []
    for path in _python_files("tests"):
        rel = str(path.relative_to(REPO))
        allowed = BENCH_TESTS.get(rel, set())
        for line, module in _imports(path):
            if (module == "bench" or module.startswith("bench.")) and module not in allowed:
                bad.append(f"{rel}:{line} imports {module}")
    assert bad == []


def test_no_module_imports_a_conftest():
    """Fixtures come from pytest; helpers from a ``helpers`` module or the harness."""
    bad = []
    for path in _python_files("tests"):
        rel = path.relative_to(REPO)
        for line, module in _imports(path):
            if module.split(".")[-1] == "conftest":
                bad.append(f"{rel}:{line} imports {module}")
    assert bad == []


def test_the_harness_imports_neither_bench_nor_a_conftest():
    modules = [m for _, m in _imports(REPO / "tests" / "harness.py")]
    assert [m for m in modules if m.startswith("bench") or m.endswith("conftest")] == []
    assert not [m for m in modules if m.startswith("tests.") and m != "tests.harness"]


def test_bench_takes_its_server_and_database_helpers_from_the_harness():
    copies = []
    for path in _python_files("bench"):
        text = path.read_text(encoding="utf-8")
        if "/healthz" in text and "wait_until_up" not in text and "wait_healthy" not in text:
            copies.append(f"{path.relative_to(REPO)} polls /healthz by hand")
        if "CREATE DATABASE" in text:
            copies.append(f"{path.relative_to(REPO)} creates a database by hand")
    assert copies == []
