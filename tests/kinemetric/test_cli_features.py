"""``kinemetric features``: one file, and a manifest into an NPZ."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kinemetric.cli import main
from kinemetric.features.sketch import SKETCH_LEVELS
from kinemetric.pipeline import extract_features
from kinemetric.synth import generate


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    """Three small synthetic clips (two BVH, one ASF/AMC) and a broken BVH, in one folder."""
    root = tmp_path_factory.mktemp("clips")
    (root / "sub").mkdir()
    walk = generate("walk", seed=1, fps=120.0, n_frames=49)
    (root / "walk.bvh").write_text(walk.to_bvh())
    (root / "sub" / "wave.bvh").write_text(generate("wave", seed=2, n_frames=30).to_bvh())
    asf, amc = generate("squat", seed=4, fps=120.0, n_frames=40).to_asf_amc()
    (root / "squat.asf").write_text(asf)
    (root / "squat.amc").write_text(amc)
    text = walk.to_bvh()
    (root / "broken.bvh").write_text(text[: text.index("MOTION")] + "MOTION\nFrames: x\n")
    return root


def write_manifest(path, rows, header="path,label,skeleton"):
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return path


def test_single_file_json_has_exactly_frames_fps_descriptor_dims_vector_vgpd(clips, capsys):
    assert main(["features", str(clips / "walk.bvh"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"frames", "fps", "descriptor", "dims", "vector", "vgpd"}
    assert (out["frames"], out["fps"], out["descriptor"], out["dims"]) == (
        49,
        120.0,
        "motion@1",
        3655,
    )
    want = extract_features(clips / "walk.bvh")
    assert len(out["vgpd"]) == 1683 and len(out["vector"]) == 3655
    np.testing.assert_allclose(out["vgpd"], want.vgpd, rtol=1e-15)
    np.testing.assert_allclose(out["vector"], want.vector, rtol=1e-15)


def test_descriptor_flag_picks_the_papers_vgpd(clips, capsys):
    assert main(["features", str(clips / "walk.bvh"), "--json", "--descriptor", "vgpd"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["descriptor"], out["dims"]) == ("vgpd@1", 1683)
    assert out["vector"] == out["vgpd"]


def test_single_file_text_summary(clips, capsys):
    assert main(["features", str(clips / "squat.amc"), "--skeleton", str(clips / "squat.asf")]) == 0
    text = capsys.readouterr().out
    assert "frames:      40" in text and "dims:        3655" in text
    assert "descriptor:  motion@1" in text and "root_motion" in text
    assert "frames used: 10 (at 30 fps)" in text
    for block in ("J_c", "JJ_d", "LL_a", "PP_a"):
        assert f"  {block} " in text


def test_single_unreadable_file_exits_1_with_the_parse_error(clips, capsys):
    assert main(["features", str(clips / "broken.bvh")]) == 1
    err = capsys.readouterr().err
    # path, line (the end of the file: its last line, "Frames: x", is line 143) and message
    assert "broken.bvh:144:" in err and "after MOTION" in err


def test_manifest_with_a_broken_clip_writes_the_others_and_exits_1(clips, tmp_path, capsys):
    manifest = write_manifest(
        clips / "m1.csv",
        ["walk.bvh,walk,", "broken.bvh,walk,", "sub/wave.bvh,wave,", "squat.amc,squat,squat.asf"],
    )
    out = tmp_path / "f.npz"
    assert main(["features", "--manifest", str(manifest), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "failed: broken.bvh" in err and "BVHParseError" in err
    with np.load(out, allow_pickle=False) as z:
        assert z["paths"].tolist() == ["walk.bvh", "sub/wave.bvh", "squat.amc"]
        assert z["labels"].tolist() == ["walk", "wave", "squat"]
        assert z["failed"].tolist() == ["broken.bvh"]
        assert z["vgpd"].shape == (3, 1683) and z["sketch"].shape == (3, len(SKETCH_LEVELS), 1683)
        assert z["sketch"].dtype == np.float32
        assert z["n_frames_used"].tolist() == [13, 30, 10]
        assert z["formats"].tolist() == ["bvh", "bvh", "amc"]
        np.testing.assert_array_equal(z["levels"], SKETCH_LEVELS)
        assert json.loads(str(z["config"])) == {
            "fps": 30.0,
            "body_scale": True,
            "descriptor": "motion",
            "max_frames": None,
        }
        assert str(z["descriptor"]) == "motion@1" and z["vectors"].shape[1] == 3655
        want = extract_features(clips / "sub" / "wave.bvh")
        np.testing.assert_array_equal(z["vgpd"][1], want.vgpd)
        np.testing.assert_array_equal(z["sketch"][1], want.sketch)


def test_manifest_in_two_processes_matches_one(clips, tmp_path):
    manifest = write_manifest(clips / "m2.csv", ["walk.bvh,a,", "sub/wave.bvh,b,"])
    one, two = tmp_path / "one.npz", tmp_path / "two.npz"
    base = ["features", "--manifest", str(manifest), "--no-progress", "--out"]
    assert main([*base, str(one)]) == 0
    assert main([*base, str(two), "--jobs", "2"]) == 0
    with np.load(one) as a, np.load(two) as b:
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.parametrize(
    ("header", "rows", "message"),
    [
        ("file,label", ["walk.bvh,a"], "lacks the column(s) path"),
        ("path,skeleton", ["walk.bvh,"], "lacks the column(s) label"),
        ("path,label", ["missing.bvh,a"], "missing.bvh does not exist"),
        ("path,label,skeleton", ["squat.amc,a,nope.asf"], "skeleton file"),
        ("path,label", [], "lists no clips"),
    ],
)
def test_bad_manifest_exits_2_before_any_work(clips, tmp_path, capsys, header, rows, message):
    manifest = write_manifest(clips / "bad.csv", rows, header=header)
    out = tmp_path / "never.npz"
    assert main(["features", "--manifest", str(manifest), "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_missing_manifest_and_bad_usage_exit_2(clips, tmp_path, capsys):
    out = str(tmp_path / "x.npz")
    assert main(["features", "--manifest", str(tmp_path / "none.csv"), "--out", out]) == 2
    assert "cannot read manifest" in capsys.readouterr().err
    assert main(["features"]) == 2
    assert main(["features", str(clips / "walk.bvh"), "--manifest", "m.csv"]) == 2
    assert main(["features", "--manifest", str(clips / "m1.csv")]) == 2
    assert "--out" in capsys.readouterr().err
