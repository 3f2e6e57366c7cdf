"""``kinemetric demo``: the sample library, and the whole first session against a real server."""

from __future__ import annotations

import csv
import os
import subprocess
import sys

import pytest

from kinemetric.commands.demo import write_library
from kinemetric.synth import MOTION_KINDS
from tests.harness import REPO, free_port


def test_write_library_lists_labeled_and_unlabeled_clips(tmp_path):
    manifest = write_library(tmp_path / "lib", n_labeled=2)
    with manifest.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 * len(MOTION_KINDS)
    assert sum(1 for r in rows if not r["label"]) == len(MOTION_KINDS)
    assert {r["label"] for r in rows if r["label"]} == set(MOTION_KINDS)
    assert all((tmp_path / "lib" / r["path"]).read_text().startswith("HIERARCHY") for r in rows)
    before = (tmp_path / "lib" / rows[0]["path"]).read_bytes()
    write_library(tmp_path / "lib", n_labeled=2)  # the same bytes again: a rerun imports nothing
    assert (tmp_path / "lib" / rows[0]["path"]).read_bytes() == before


@pytest.mark.slow
@pytest.mark.server  # the demo starts an API server
@pytest.mark.timeout(600)
def test_demo_starts_a_server_imports_trains_and_searches(tmp_path):
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("KINEMETRIC_")}
    env.pop("DATABASE_URL", None)
    env["PYTHONPATH"] = str(REPO)
    cmd = [sys.executable, "-m", "kinemetric.cli", "demo", "--url", f"http://127.0.0.1:{port}"]
    cmd += ["--exit", "--no-progress", "--per-kind", "2"]
    out = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=560)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "3/5 imported: 30 new, 0 already there; 30 clips ready" in out.stdout
    assert "training done: model version 1" in out.stdout
    assert "(learned metric, model version 1)" in out.stdout
    assert f"open http://127.0.0.1:{port}/ui/" in out.stdout
    assert (tmp_path / "var" / "kinemetric.db").is_file()  # the default settings, in the cwd
