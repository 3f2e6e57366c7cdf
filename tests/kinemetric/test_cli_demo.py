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
    assert "(unlabeled; learned metric, model version 1):" in out.stdout
    assert f"open http://127.0.0.1:{port}/ui/" in out.stdout
    assert (tmp_path / "var" / "kinemetric.db").is_file()  # the default settings, in the cwd


def test_the_command_to_try_is_printed_as_the_user_can_type_it(tmp_path, monkeypatch):
    # The demo said "try: kinemetric search …", but after `make demo` the command is in
    # .venv/bin, not on PATH: the line must work when pasted.
    import kinemetric.commands.demo as demo

    bin_dir = tmp_path / ".venv" / "bin"
    bin_dir.mkdir(parents=True)
    (bin_dir / "kinemetric").write_text("#!/bin/sh\n")
    monkeypatch.setattr(demo.sys, "executable", str(bin_dir / "python"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(demo.shutil, "which", lambda name: None)
    assert demo.command_name() == ".venv/bin/kinemetric"
    monkeypatch.setattr(demo.shutil, "which", lambda name: str(bin_dir / "kinemetric"))
    assert demo.command_name() == "kinemetric"  # an activated environment
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    monkeypatch.setattr(demo.shutil, "which", lambda name: "/usr/bin/kinemetric")  # another one
    assert demo.command_name() == str(bin_dir / "kinemetric")


def test_a_port_held_by_another_service_is_one_message_with_a_free_port_to_use(tmp_path, capsys):
    import http.server
    import threading

    from kinemetric.cli import main

    class NotFound(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802
            self.send_error(404)

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), NotFound)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    port = server.server_address[1]
    try:
        code = main(["demo", "--url", f"http://127.0.0.1:{port}", "--dir", str(tmp_path / "d")])
    finally:
        server.shutdown()
    assert code == 1
    err = capsys.readouterr().err
    assert "not a Kinemetric server" in err
    assert f"make demo PORT={port + 1}" in err and err.count("\n") == 1
