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
