"""The CLI on a server: `import` fails fast; `search`, `retrain`, `reindex`, `jobs`, `models`."""

from __future__ import annotations

import http.server
import json
import re
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

import kinemetric.commands.remote as remote
from kinemetric.cli import build_parser, main
from kinemetric.client import Client
from kinemetric.synth import generate
from service.api.cli import main_import
from tests.service.helpers import ADMIN_TOKEN
from worker.loop import Worker


@pytest.fixture
def folder(tmp_path):
    root = tmp_path / "clips"
    for kind in ("walk", "squat", "wave"):
        (root / kind).mkdir(parents=True)
        for seed in range(3):
            bvh = generate(kind, seed=seed, n_frames=40).to_bvh()
            (root / kind / f"{kind}_{seed}.bvh").write_text(bvh)
    return root


@pytest.fixture
def not_kinemetric():
    """An HTTP server on 127.0.0.1 that answers 404 to everything (a wrong --url)."""

    class NotFound(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802
            self.send_error(404)

        do_POST = do_GET  # noqa: N815

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), NotFound)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


def test_import_with_the_server_down_is_one_message_in_seconds(folder, capsys):
    args = build_parser().parse_args(["import", str(folder), "--url", "http://127.0.0.1:9"])
    started = time.monotonic()
    assert main_import(args) == 2
    elapsed = time.monotonic() - started
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1, captured.err
    assert "cannot reach the Kinemetric server at http://127.0.0.1:9" in captured.err
    assert "Connection refused" in captured.err
    assert elapsed < 10  # four attempts with backoff 0.5, 1, 2 s; not one per file


def test_import_to_a_wrong_url_is_one_message(folder, not_kinemetric, capsys):
    args = build_parser().parse_args(["import", str(folder), "--url", not_kinemetric])
    assert main_import(args) == 2
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1, captured.err
    assert "answered HTTP 404 to GET /healthz" in captured.err
    assert "not a Kinemetric server" in captured.err
    assert "FAILED" not in captured.out


@pytest.fixture
def wired(app, monkeypatch):
    """Make the CLI's clients talk to ``app`` through a TestClient."""
    with TestClient(app) as http:

        def make(url, **kw):
            kw.pop("timeout_s", None)
            kw["http"] = http
            return Client(url, **kw)

        monkeypatch.setattr(remote, "Client", make)
        monkeypatch.setattr("service.api.cli.Client", make)
        yield http


def _drain_in_background(app, settings, stop: threading.Event) -> threading.Thread:
    def run():
        worker = Worker(settings, session_factory=app.state.session_factory)
        while not stop.is_set():
            if not worker.run_once():
                time.sleep(0.05)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_import_retrain_wait_then_search_jobs_models(app, settings, wired, folder, capsys):
    (folder / "junk.bvh").write_bytes(b"this is not a motion file at all\n" * 4)
    stop = threading.Event()
    thread = _drain_in_background(app, settings, stop)
    try:
        code = main(
            ["import", str(folder), "--url", "http://km", "--label-from-folder", "--token",
             ADMIN_TOKEN, "--wait", "--retrain", "--activate", "always", "--no-progress"]
        )  # fmt: skip
        out = capsys.readouterr().out
        assert code == 1, out  # junk.bvh failed: the import says so, the rest went through
        assert "10 files: 9 uploaded, 0 already on the server (0 relabeled), 1 failed" in out
        assert "failures by reason: 1 x HTTP 415" in out
        assert "training queued: job j_" in out
        assert "training done: model version 1" in out

        assert main(["models", "--url", "http://km"]) == 0
        out = capsys.readouterr().out
        assert out.splitlines()[0].split()[:2] == ["version", "status"]
        assert out.splitlines()[1].split()[:3] == ["1", "ready", "*"]

        assert main(["jobs", "--url", "http://km", "--kind", "train"]) == 0
        lines = capsys.readouterr().out.splitlines()
        assert len(lines) == 2 and "train" in lines[1] and "done" in lines[1]
        assert "model 1 (admin)" in lines[1]  # queued by a retrain, not by the auto policy

        query = str(folder / "wave" / "wave_1.bvh")
        assert main(["search", query, "-k", "3", "--url", "http://km"]) == 0
        out = capsys.readouterr().out
        assert out.startswith("3 nearest clips, metric learned, model version 1")
        assert "wave" in out.splitlines()[2]  # the nearest clip is the same file

        assert main(["retrain", "--url", "http://km", "--token", ADMIN_TOKEN, "--wait",
                     "--no-progress", "--activate", "never"]) == 0  # fmt: skip
        out = capsys.readouterr().out
        assert "training done: model version 2" in out

        assert main(["reindex", "--url", "http://km", "--token", ADMIN_TOKEN,
                     "--descriptor", "fancy"]) == 1  # fmt: skip
        err = capsys.readouterr().err
        assert "HTTP 422" in err and "known descriptors: motion, vgpd" in err
        assert main(["reindex", "--url", "http://km", "--token", ADMIN_TOKEN, "--descriptor",
                     "motion", "--wait", "--no-progress"]) == 0  # fmt: skip
        out = capsys.readouterr().out
        assert "reindex queued: job j_" in out and "9 clip(s) to compute for motion@1" in out
        assert "reindex done: 9/9 ready clips have motion@1 vectors" in out
        assert "queued for model 3 on motion@1" in out
        assert main(["models", "--url", "http://km"]) == 0
        lines = capsys.readouterr().out.splitlines()
        assert lines[0].split()[:3] == ["version", "status", "descriptor"]
        assert [line.split()[0] for line in lines[1:4]] == ["3", "2", "1"]
        assert "motion@1" in lines[1] and "vgpd@1" in lines[3]
        assert " tie (v1)" in lines[2]  # model 2: the same clips as model 1, within noise
        # model 1 had no active model to compare with: "R-prec Euclid - lab/unl/cls"
        assert re.search(r"\d\.\d{3} +\d\.\d{3} +- +\d+/\d+/\d+", lines[3]), lines[3]
    finally:
        stop.set()
        thread.join(timeout=30)


def test_retrain_without_any_token_says_where_to_find_one(wired, monkeypatch, tmp_path, capsys):
    monkeypatch.delenv("KINEMETRIC_ADMIN_TOKEN", raising=False)
    monkeypatch.setenv("KINEMETRIC_DATA_DIR", str(tmp_path / "nothing"))
    assert main(["retrain", "--url", "http://km"]) == 2
    assert "no admin token: pass --token" in capsys.readouterr().err


def test_retrain_reads_the_token_file_of_the_data_folder(wired, monkeypatch, tmp_path, capsys):
    monkeypatch.delenv("KINEMETRIC_ADMIN_TOKEN", raising=False)
    monkeypatch.setenv("KINEMETRIC_DATA_DIR", str(tmp_path))
    (tmp_path / "admin_token").write_text(ADMIN_TOKEN + "\n")
    assert main(["retrain", "--url", "http://km"]) == 1  # the token is right; no clips yet
    err = capsys.readouterr().err
    assert "HTTP 422" in err and "labeled" in err


def test_search_by_an_amc_file_finds_its_asf_as_import_does(
    app, settings, wired, folder, tmp_path, capsys
):
    stop = threading.Event()
    thread = _drain_in_background(app, settings, stop)
    try:
        assert main(["import", str(folder), "--url", "http://km", "--wait", "--no-progress"]) == 0
        capsys.readouterr()
        kick = tmp_path / "kick"
        (kick / "asf").mkdir(parents=True)
        asf, amc = generate("kick", seed=5, n_frames=40).to_asf_amc()
        (kick / "asf" / "HDM_xx.asf").write_text(asf)  # the HDM05 layout: a sibling folder
        (kick / "amc").mkdir()
        (kick / "amc" / "HDM_xx_kick_01.amc").write_text(amc)
        assert main(["search", str(kick / "amc" / "HDM_xx_kick_01.amc"), "-k", "2",
                     "--url", "http://km"]) == 0  # fmt: skip
        captured = capsys.readouterr()
        assert "skeleton: " in captured.err and "HDM_xx.asf (found beside the AMC" in captured.err
        assert captured.out.startswith("2 nearest clips")
        (kick / "asf" / "HDM_xx.asf").unlink()
        assert main(["search", str(kick / "amc" / "HDM_xx_kick_01.amc"), "--url", "http://km"]) == 2
        err = capsys.readouterr().err
        assert "is an AMC file and no ASF was found beside it" in err and "--skeleton ASF" in err
    finally:
        stop.set()
        thread.join(timeout=30)


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["search", "c_x", "-k", "0"], "argument -k: 0 is not >= 1"),
        (["search", "c_x", "-k", "nan"], "argument -k: 'nan' is not a whole number"),
        (["search", "c_x", "--timeout", "inf"], "argument --timeout: 'inf' is not a finite"),
        (["search", "c_x", "--timeout", "-1"], "argument --timeout: '-1' is not a finite"),
        (
            ["search", "c_x", "--segments", "--start", "nan", "--end", "1"],
            "argument --start: 'nan'",
        ),
        (["search", "c_x", "--segments", "--start", "0", "--end", "-1"], "argument --end: '-1' is"),
        (["models", "--url", "127.0.0.1:8000"], "argument --url: the server URL '127.0.0.1:8000'"),
        (["jobs", "--limit", "-2"], "argument --limit: -2 is not >= 1"),
        (["import", "x", "--jobs", "0"], "argument --jobs: 0 is not >= 1"),
        (["demo", "--url", "ftp://x"], "argument --url: the server URL 'ftp://x'"),
    ],
)
def test_nonsense_values_are_usage_errors_naming_the_flag(argv, flag, capsys):
    with pytest.raises(SystemExit) as exited:
        main(argv)
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert flag in err, err
    assert "Traceback" not in err


def test_an_id_that_is_not_one_segment_is_refused_before_sending(wired, capsys):
    assert main(["jobs", "../admin/retrain", "--url", "http://km"]) == 1
    assert "'../admin/retrain' is not an id" in capsys.readouterr().err


def test_a_url_with_v1_says_to_give_the_base_url(not_kinemetric, capsys):
    assert main(["models", "--url", f"{not_kinemetric}/v1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("kinemetric models: HTTP 404 on GET /v1/models")
    assert "without /v1 or /ui" in err


def test_search_on_a_folder_says_it_is_a_folder(folder, capsys):
    assert main(["search", str(folder), "--url", "http://127.0.0.1:9"]) == 2
    assert "is a folder: give one motion file, or a clip id" in capsys.readouterr().err


def test_search_segments_finds_a_moment_inside_a_take(app, settings, wired, tmp_path, capsys):
    # A take of three 4 s motions, and the middle one as a file of its own: its best moment is
    # its own range of the take (4-8 s), printed with the time range.
    n = int(4.0 * 30)
    pieces = [generate(k, seed=5, n_frames=n, proportion_jitter=0.0)
              for k in ("walk", "squat", "wave")]  # fmt: skip
    take = type(pieces[0])(
        kind="take",
        skeleton=pieces[0].skeleton,
        rotations=np.concatenate([p.rotations for p in pieces]),
        root_position=np.concatenate([p.root_position for p in pieces]),
        fps=30.0,
    )
    (tmp_path / "takes").mkdir()
    (tmp_path / "takes" / "take.bvh").write_text(take.to_bvh())
    query = tmp_path / "squat.bvh"
    query.write_text(pieces[1].to_bvh())
    stop = threading.Event()
    thread = _drain_in_background(app, settings, stop)
    try:
        assert main(["import", str(tmp_path / "takes"), "--url", "http://km", "--wait",
                     "--no-progress"]) == 0  # fmt: skip
        capsys.readouterr()
        assert main(["search", str(query), "--segments", "-k", "2", "--metric", "euclidean",
                     "--url", "http://km"]) == 0  # fmt: skip
        lines = capsys.readouterr().out.splitlines()
        assert lines[0].startswith("2 nearest moments, metric euclidean, model version none")
        header = ["#", "distance", "label", "name", "from", "s", "to", "s", "clip"]
        assert lines[1].split() == header
        first = lines[2].split()
        assert first[3] == "take" and (float(first[4]), float(first[5])) == (4.0, 8.0)
        take_id = first[6]

        # A range of the take, named by its id or by its name: its other moments (the query's
        # own range left out)
        assert main(["search", take_id, "--segments", "--start", "4", "--end", "8",
                     "--metric", "euclidean", "--url", "http://km"]) == 0  # fmt: skip
        by_id = capsys.readouterr().out
        assert main(["search", "take", "--segments", "--start", "4", "--end", "8",
                     "--metric", "euclidean", "--url", "http://km"]) == 0  # fmt: skip
        assert capsys.readouterr().out == by_id
        assert main(["search", "take", "-k", "1", "--url", "http://km"]) == 0  # clips, by name
        assert capsys.readouterr().out.startswith("0 nearest clips")  # the take is alone
        assert main(["search", "no such take", "--url", "http://km"]) == 1
        assert "no live clip is named 'no such take'" in capsys.readouterr().err
        assert main(["search", "missing.bvh", "--url", "http://km"]) == 2
        assert "no file 'missing.bvh'" in capsys.readouterr().err
        lines = by_id.splitlines()
        assert lines[0].startswith(f"{len(lines) - 2} nearest moments") and len(lines) > 2
        for line in lines[2:]:
            start, end = (float(v) for v in line.split()[4:6])
            assert end <= 4.0 or start >= 8.0, line

        # Refined, the file's best moment is still its own range, and the answer says so
        argv = ["search", str(query), "--segments", "--refine", "--refine-candidates", "1", "-k",
                "2", "--metric", "euclidean", "--json", "--url", "http://km"]  # fmt: skip
        assert main(argv) == 0
        answer = json.loads(capsys.readouterr().out)
        assert answer["refined"] == 1
        best = answer["results"][0]
        assert (best["start_s"], best["end_s"]) == pytest.approx((4.0, 8.0), abs=0.05)
    finally:
        stop.set()
        thread.join(timeout=30)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["search", "c_x", "--segments", "--start", "1"], "--start and --end go together"),
        (["search", "c_x", "--start", "1", "--end", "2"], "--start/--end take a time range"),
        (["search", "c_x", "--refine"], "--refine goes with --segments"),
        (["search", "c_x", "--segments", "--refine-candidates", "3"], "goes with --refine"),
    ],
)
def test_a_time_range_needs_both_ends_and_segments(argv, message, capsys):
    assert main([*argv, "--url", "http://127.0.0.1:9"]) == 2
    assert message in capsys.readouterr().err
