from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import sqlalchemy as sa

from kinemetric import synth
from service.blobstore import BlobStore
from service.db.base import utcnow
from service.db.engine import make_engine, make_session_factory
from service.db.migrate import upgrade
from service.db.models import Clip
from service.db.queue import enqueue_ingest
from service.db.repositories import ClipRepository
from worker.cli import register

REPO = Path(__file__).resolve().parents[2]


def _env(url: str, data_dir: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("KINEMETRIC_")}
    env.update(
        DATABASE_URL=url,
        KINEMETRIC_DATA_DIR=str(data_dir),
        KINEMETRIC_WORKER_POLL_S="0.05",
        PYTHONPATH=str(REPO),
    )
    return env


def test_register_adds_the_worker_subcommand():
    parser = argparse.ArgumentParser(prog="kinemetric")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["worker", "--once", "--worker-id", "w9", "--poll-s", "0.5"])
    assert (args.once, args.worker_id, args.poll_s, args.migrate) == (True, "w9", 0.5, False)
    assert callable(args.func)


def test_the_entry_point_is_declared():
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    commands = meta["project"]["entry-points"]["kinemetric.commands"]
    assert commands["worker"] == "worker.cli:register"


def test_once_ingests_the_queued_clips_and_exits(tmp_path):
    url = f"sqlite:///{tmp_path / 'k.db'}"
    upgrade(url)
    data = synth.generate("wave", seed=3, n_frames=30).to_bvh().encode()
    sha, size = BlobStore(tmp_path / "var" / "blobs").put_bytes(data)
    engine = make_engine(url)
    try:
        factory = make_session_factory(engine)
        with factory() as s, s.begin():
            clip = ClipRepository(s).add(
                name="wave", format="bvh", sha256=sha, size_bytes=size, now=utcnow()
            )
            enqueue_ingest(s, clip, now=utcnow())
            clip_id = clip.id
        done = subprocess.run(
            [sys.executable, "-m", "worker", "--once"],
            env=_env(url, tmp_path / "var"),
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        with factory() as s:
            assert s.get(Clip, clip_id).status == "ready"
    finally:
        engine.dispose()


def test_refuses_an_unmigrated_database_and_migrate_fixes_it(tmp_path):
    url = f"sqlite:///{tmp_path / 'k.db'}"
    env = _env(url, tmp_path / "var")
    cmd = [sys.executable, "-m", "worker", "--once"]
    refused = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2
    assert "--migrate" in refused.stderr
    ok = subprocess.run(cmd + ["--migrate"], env=env, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_the_idle_worker_cleanly(tmp_path, signum):
    url = f"sqlite:///{tmp_path / 'k.db'}"
    upgrade(url)
    proc = subprocess.Popen(
        [sys.executable, "-m", "worker", "-v"],
        env=_env(url, tmp_path / "var"),
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        line = ""
        while "started" not in line and time.monotonic() < deadline:
            line = proc.stderr.readline()
        assert "started" in line
        proc.send_signal(signum)
        assert proc.wait(timeout=30) == 0
        assert "stopping" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_kinemetric_command_finds_the_worker_through_its_entry_point():
    from kinemetric.cli import build_parser

    args = build_parser().parse_args(["worker", "--once"])
    assert args.once and args.func.__module__ == "worker.cli"


def test_sigterm_during_training_gives_the_job_back(tmp_path):
    from kinemetric.pipeline import extract_features
    from service.db.models import Job, Model
    from service.db.queue import enqueue_training

    url = f"sqlite:///{tmp_path / 'k.db'}"
    upgrade(url)
    engine = make_engine(url)
    try:
        factory = make_session_factory(engine)
        now = utcnow()
        with factory() as s, s.begin():
            clips = ClipRepository(s)
            for i, m in enumerate(synth.generate_dataset(4, kinds=("walk", "jump"), n_frames=30)):
                f = extract_features(m.to_bvh().encode(), format="bvh")
                clip = clips.add(
                    name=f"c{i}",
                    format="bvh",
                    sha256=f"{i:064x}",
                    size_bytes=1,
                    label=m.kind,
                    now=now,
                )
                clips.upsert_features(
                    clip.id,
                    vgpd=f.vgpd,
                    sketch=f.sketch,
                    n_frames_used=30,
                    body_size_m=1.7,
                    config_version="fc",
                    now=now,
                )
                clips.mark_ready(clip, frames=30, fps=30, duration_s=1, skeleton={}, now=now)
            enqueue_training(s, now=now, descriptor="vgpd@1")
        proc = subprocess.Popen(
            [sys.executable, "-m", "worker", "-v"],
            # The clips above have features but no stored file: without the override the
            # installation check refuses a database of clips beside a folder of no blob.
            env=_env(url, tmp_path / "var") | {"KINEMETRIC_ADOPT_DATA_DIR": "true"},
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            line = ""
            while "claimed" not in line:
                line = proc.stderr.readline()
                assert line or proc.poll() is None, "worker exited before claiming"
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=60) == 0
            log = proc.stderr.read()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            proc.stderr.close()
        assert "released" in log
        with factory() as s:
            job = s.scalars(sa.select(Job)).one()
            model = s.scalars(sa.select(Model)).one()
        assert (job.status, job.attempts, job.worker_id) == ("queued", 0, None)
        assert model.status == "training"
    finally:
        engine.dispose()


def test_kinds_limits_what_the_worker_takes_and_unknown_kinds_are_refused(
    tmp_path, monkeypatch, caplog
):
    from service.db.queue import JobQueue
    from service.db.repositories import JobRepository
    from worker.cli import main

    url = f"sqlite:///{tmp_path / 'k.db'}"
    upgrade(url)
    for name, value in _env(url, tmp_path / "var").items():
        monkeypatch.setenv(name, value)
    engine = make_engine(url)
    try:
        factory = make_session_factory(engine)
        job_id = JobQueue(factory).enqueue("ingest", {"clip_id": 12345})
        assert main(["--once", "--kinds", "train"]) == 0
        with factory() as s:
            assert JobRepository(s).get_by_public_id(job_id).status == "queued"
        monkeypatch.setenv("KINEMETRIC_WORKER_KINDS", "train")
        assert main(["--once"]) == 0
        with factory() as s:
            assert JobRepository(s).get_by_public_id(job_id).status == "queued"
        assert main(["--once", "--kinds", "ingest,trian"]) == 2
        assert "--kinds: unknown job kind(s) 'trian'; the kinds are ingest, train" in caplog.text
        monkeypatch.setenv("KINEMETRIC_WORKER_KINDS", "nope")
        assert main(["--once"]) == 2
        assert "KINEMETRIC_WORKER_KINDS: unknown job kind(s) 'nope'" in caplog.text
    finally:
        engine.dispose()


def test_an_invalid_setting_stops_the_worker_naming_it(tmp_path, monkeypatch, caplog):
    from worker.cli import main

    for name, value in _env(f"sqlite:///{tmp_path / 'k.db'}", tmp_path / "var").items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("KINEMETRIC_AUTO_RETRAIN", "maybe")
    assert main(["--once"]) == 2
    assert "invalid configuration" in caplog.text
    assert "auto_retrain='maybe': use on or off" in caplog.text
    assert "Traceback" not in caplog.text
