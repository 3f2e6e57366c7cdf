"""The distribution's extras (issue 11 item 6): the library installs and imports alone.

``pip install kinemetric`` brings numpy, scipy, scikit-learn and the few small libraries the
readers and the command line use; ``[service]`` the web stack, ``[eval]`` matplotlib, ``[dev]``
the tools. Checked offline: the declared metadata (``pyproject.toml``), and the library imported
in a child process where every package of the extras is made impossible to import.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib

from tests.harness import REPO

PROJECT = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]
LIBRARY = {"numpy", "scipy", "scikit-learn", "threadpoolctl", "c3d", "tqdm", "httpx"}
SERVICE = {"fastapi", "sqlalchemy", "psycopg", "uvicorn", "alembic", "prometheus-client"}
#: Import names of the packages only an extra brings.
EXTRA_MODULES = (
    "fastapi", "fastapi_offline", "starlette", "uvicorn", "sqlalchemy", "alembic", "psycopg",
    "pydantic", "pydantic_settings", "python_multipart", "multipart", "prometheus_client",
    "matplotlib",
)  # fmt: skip


def _names(requirements: list[str]) -> set[str]:
    return {re.split(r"[\[<>=!~; ]", r, maxsplit=1)[0].lower() for r in requirements}


def test_the_base_install_is_the_library_alone():
    assert _names(PROJECT["dependencies"]) == LIBRARY


def test_the_extras_carry_the_service_the_plots_and_the_tools():
    extras = {name: _names(reqs) for name, reqs in PROJECT["optional-dependencies"].items()}
    assert extras["service"] >= SERVICE and "fastapi-offline" in extras["service"]
    assert "matplotlib" in extras["eval"]
    assert extras["dev"] >= {"pytest", "ruff", "mypy", "import-linter", "playwright"}
    assert "kinemetric[service,eval]" in PROJECT["optional-dependencies"]["dev"]


_BLOCKED_IMPORTS = f"""
import importlib.abc, sys
BLOCKED = {EXTRA_MODULES!r}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None
sys.meta_path.insert(0, Block())
"""


def _run_without_extras(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", _BLOCKED_IMPORTS + code],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_library_imports_and_extracts_features_without_any_extra():
    done = _run_without_extras(
        "import kinemetric, kinemetric.features, kinemetric.learn, kinemetric.pipeline\n"
        "import kinemetric.io, kinemetric.evaluate, kinemetric.client, kinemetric.synth\n"
        "from kinemetric.pipeline import extract_features\n"
        "bvh = kinemetric.synth.generate('walk', seed=0, n_frames=40).to_bvh().encode()\n"
        "print(extract_features(bvh).vector.shape)\n"
        "assert not {m for m in sys.modules if m.split('.')[0] in BLOCKED}\n"
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().startswith("(")


def test_the_command_line_names_the_extra_a_command_needs():
    done = _run_without_extras(
        "from kinemetric.cli import main\nassert main(['inspect', '--help']) == 0\n"
    )
    assert done.returncode == 0, done.stderr
    done = _run_without_extras("from kinemetric.cli import main\nsys.exit(main(['serve']))\n")
    assert done.returncode == 2, done.stderr
    assert "pip install 'kinemetric[service]'" in done.stderr
