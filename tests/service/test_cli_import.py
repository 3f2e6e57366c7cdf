"""``kinemetric import``: folders and manifests, AMC skeletons, resuming, failures, exit codes."""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from kinemetric.cli import build_parser
from kinemetric.synth import generate
from service.api.cli import ImportItem, collect_items, import_items, main_import
from worker.loop import Worker


def _write_manifest(root: Path, rows: list[dict[str, str]]) -> Path:
    path = root / "manifest.csv"
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["path", "label", "skeleton"])
        writer.writeheader()
        writer.writerows(rows)
    return path


@pytest.fixture
def library(tmp_path: Path) -> Path:
    root = tmp_path / "lib"
    (root / "bvh").mkdir(parents=True)
    (root / "amc").mkdir()
    for seed, kind in enumerate(("walk", "kick")):
        (root / "bvh" / f"{kind}.bvh").write_text(generate(kind, seed=seed, n_frames=40).to_bvh())
    asf, amc = generate("squat", seed=5, n_frames=40).to_asf_amc()
    (root / "amc" / "actor.asf").write_text(asf)
    (root / "amc" / "squat.amc").write_text(amc)
    return root


def test_collect_items_from_a_folder_pairs_amc_with_its_asf(library):
    items = collect_items(library, label_from_folder=True)
    by_name = {i.path.name: i for i in items}
    assert set(by_name) == {"walk.bvh", "kick.bvh", "squat.amc"}
    assert by_name["squat.amc"].skeleton == library / "amc" / "actor.asf"
    assert by_name["walk.bvh"].label == "bvh" and by_name["walk.bvh"].skeleton is None
    assert all(i.label == "x" for i in collect_items(library, label="x"))


def test_collect_items_finds_hdm05_style_skeletons_by_name(tmp_path):
    root = tmp_path / "hdm"
    for folder in ("asf", "kick", "walk"):
        (root / folder).mkdir(parents=True)
    for actor in ("HDM_bd", "HDM_b"):
        (root / "asf" / f"{actor}.asf").write_text(":version 1.10\n")
    (root / "kick" / "HDM_bd_kick_001_120.amc").write_text(":FULLY-SPECIFIED\n")
    (root / "walk" / "HDM_bk_walk_001_120.amc").write_text(":FULLY-SPECIFIED\n")
    items = {i.path.name: i for i in collect_items(root)}
    assert items["HDM_bd_kick_001_120.amc"].skeleton == root / "asf" / "HDM_bd.asf"  # longest
    assert items["HDM_bk_walk_001_120.amc"].skeleton == root / "asf" / "HDM_b.asf"


def test_collect_items_from_a_manifest(library):
    manifest = _write_manifest(
        library,
        [
            {"path": "bvh/walk.bvh", "label": "walk", "skeleton": ""},
            {"path": "amc/squat.amc", "label": "squat", "skeleton": "amc/actor.asf"},
            {"path": "bvh/kick.bvh", "label": "", "skeleton": ""},
        ],
    )
    items = collect_items(manifest)
    assert items == [
        ImportItem(library / "bvh/walk.bvh", "walk", None),
        ImportItem(library / "amc/squat.amc", "squat", library / "amc/actor.asf"),
        ImportItem(library / "bvh/kick.bvh", None, None),
    ]
    with pytest.raises(ValueError, match="'path' column"):
        bad = library / "bad.csv"
        bad.write_text("file,label\nx,y\n")
        collect_items(bad)
    with pytest.raises(ValueError, match="missing does not exist"):
        collect_items(library / "missing")


def test_import_uploads_resumes_relabels_and_reports_failures(app, settings, library):
    (library / "junk.bvh").write_bytes(b"this is not a motion file at all\n" * 4)
    manifest = _write_manifest(
        library,
        [
            {"path": "bvh/walk.bvh", "label": "walk", "skeleton": ""},
            {"path": "amc/squat.amc", "label": "squat", "skeleton": "amc/actor.asf"},
            {"path": "junk.bvh", "label": "junk", "skeleton": ""},
            {"path": "gone.bvh", "label": "gone", "skeleton": ""},
        ],
    )
    items = collect_items(manifest)
    summary = import_items(items, url="", client=TestClient(app), jobs=1, progress=False)
    assert (summary.uploaded, summary.skipped) == (2, 0)
    failed = dict(summary.failed)
    assert "HTTP 415" in failed[str(library / "junk.bvh")]
    assert str(library / "gone.bvh") in failed
    assert not summary.ok

    Worker(settings, session_factory=app.state.session_factory).run_once()
    Worker(settings, session_factory=app.state.session_factory).run_once()
    relabeled = [ImportItem(i.path, "squat_deep", i.skeleton) for i in items[1:2]] + items[:1]
    again = import_items(relabeled, url="", client=TestClient(app), jobs=1, progress=False)
    assert (again.uploaded, again.skipped, again.relabeled, again.failed) == (0, 2, 1, [])
    with TestClient(app) as client:
        labels = {c["name"]: c["label"] for c in client.get("/v1/clips").json()["items"]}
        assert labels == {"walk": "walk", "squat": "squat_deep"}
        assert {c["status"] for c in client.get("/v1/clips").json()["items"]} == {"ready"}


def test_main_import_exit_codes(tmp_path, capsys):
    parser = build_parser()
    empty = tmp_path / "empty"
    empty.mkdir()
    args = parser.parse_args(["import", str(empty), "--url", "http://127.0.0.1:9"])
    assert main_import(args) == 2
    assert "no motion files" in capsys.readouterr().err
    (empty / "a.bvh").write_text(generate("walk", seed=0, n_frames=20).to_bvh())
    args = parser.parse_args(["import", str(empty), "--url", "http://127.0.0.1:9", "--retrain"])
    assert main_import(args) == 2  # --retrain without --token
    args = parser.parse_args(
        ["import", str(empty), "--url", "http://127.0.0.1:9", "--timeout", "0.5"]
    )
    assert isinstance(args, argparse.Namespace)
    assert main_import(args) == 2  # nothing listens on port 9: one message, before any upload
    captured = capsys.readouterr()
    assert "cannot reach the Kinemetric server at http://127.0.0.1:9" in captured.err
    assert "FAILED" not in captured.out
