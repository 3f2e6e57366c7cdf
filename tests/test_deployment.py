"""The deployment files parse: docker-compose.yml through Debian's docker-compose (no engine)."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from tests.harness import REPO, skip_or_fail


@pytest.fixture(scope="module")
def compose() -> str:
    path = shutil.which("docker-compose")
    if path is None:
        skip_or_fail("docker-compose is not installed (.ci/tool-deps.sh installs it)")
    return path


def test_compose_file_is_valid_without_any_environment(compose):
    out = subprocess.run(
        [compose, "-f", str(REPO / "docker-compose.yml"), "config"],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin"},
    )
    assert out.returncode == 0, out.stderr
    for service in ("db:", "migrate:", "api:", "worker:"):
        assert service in out.stdout
    assert "alembic" in out.stdout  # migrations run once, by the one-shot service


def test_dockerfile_installs_the_project_and_runs_as_a_user():
    text = (REPO / "Dockerfile").read_text()
    assert "constraints.txt" in text and "USER" in text


def test_package_metadata_uses_the_current_setuptools_forms():
    """Installing printed `project.license as a TOML table is deprecated` three times."""
    import tomllib

    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert meta["project"]["license"] == "Apache-2.0"  # an SPDX expression, not a table
    requires = " ".join(meta["build-system"]["requires"])
    assert "setuptools>=77" in requires  # the first setuptools that reads SPDX strings


@pytest.mark.slow
def test_the_editable_install_prints_no_setuptools_warning(tmp_path):
    """`make install` printed setuptools' "Editable installation ... be careful" warning.

    The flat layout made setuptools pick its meta-path finder, which warns at every install;
    the root mapped as the package directory gives a plain ``.pth`` file, which does not.
    """
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "-e", str(REPO)]
        # into a prefix of its own; --ignore-installed, or pip uninstalls the project's own
        # editable install from the environment running the tests
        + ["--prefix", str(tmp_path / "prefix"), "--ignore-installed"],
        capture_output=True,
        text=True,
        timeout=240,
    )
    if out.returncode != 0 and "No matching distribution" in out.stderr:
        skip_or_fail(f"the build dependencies cannot be installed here: {out.stderr[-300:]}")
    assert out.returncode == 0, out.stderr
    backend = [line for line in out.stderr.splitlines() if "Location '" not in line]
    assert not any("Warning" in line for line in backend), "\n".join(backend)
    pth = list((tmp_path / "prefix").glob("lib/python*/site-packages/__editable__.*.pth"))
    assert [p.read_text().strip() for p in pth] == [str(REPO)]
    from importlib.metadata import entry_points

    assert "serve" in {e.name for e in entry_points(group="kinemetric.commands")}  # still there
