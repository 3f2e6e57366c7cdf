"""``kinemetric inspect``: text and JSON descriptions, and errors on stderr with exit code 1."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from kinemetric.commands.inspect import register

DATA = Path(__file__).resolve().parents[1] / "data"


def run(argv: list[str]) -> int:
    """Parse ``argv`` with a parser holding only ``inspect`` and run it."""
    parser = argparse.ArgumentParser(prog="kinemetric")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_text_output_of_a_bvh(capsys):
    assert run(["inspect", str(DATA / "tiny.bvh")]) == 0
    out = capsys.readouterr().out
    assert "format:      bvh" in out
    assert "joints:      4: Hips Spine Head LeftLeg" in out
    assert "units:       cm" in out and "fps:         25" in out and "frames:      3" in out
    assert "duration:    0.120 s" in out
    assert "ZXY x1" in out and "centimetres" in out
    # tiny.bvh is no full body: the mapping says what is missing.
    assert "mapping:     none:" in out and "lsho" in out


def test_json_output_of_an_amc(capsys):
    code = run(["inspect", str(DATA / "tiny.amc"), "--skeleton", str(DATA / "tiny.asf"), "--json"])
    assert code == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "amc" and info["frames"] == 3 and info["fps"] == 120.0
    assert info["joints"] == ["root", "lowerback", "lfemur", "head", "ltibia"]
    assert info["units"] == "inch*0.45" and info["up_axis"] == "y"
    assert info["mapping"] is None and "lsho" in info["mapping_missing"]
    assert any("120 fps" in d for d in info["diagnostics"])


@pytest.mark.realdata
def test_real_clip_shows_the_canonical_mapping(capsys, mocap_dev):
    path = mocap_dev / "bandai_namco" / "dash" / "dataset-1_dash_normal_001.bvh"
    assert run(["inspect", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_joints"] == 22 and info["frames"] == 20 and info["fps"] == 30.0
    assert info["mapping"]["lsho"] == "UpperArm_L" and info["mapping"]["root"] == "Hips"


def test_asf_alone_is_described_as_a_skeleton(capsys):
    assert run(["inspect", str(DATA / "tiny.asf")]) == 0
    out = capsys.readouterr().out
    assert "format:      asf" in out and "bones:       4" in out
    assert "lfemur" in out and "rx ry rz" in out and "inch*0.45" in out
    assert run(["inspect", str(DATA / "tiny.asf"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["bones"]["ltibia"] == "rx" and info["angle_unit"] == "deg"


def test_parse_error_goes_to_stderr_with_exit_code_1(capsys, tmp_path):
    bad = tmp_path / "bad.bvh"
    bad.write_bytes((DATA / "tiny.bvh").read_bytes().replace(b"Frames: 3", b"Frames: 4"))
    assert run(["inspect", str(bad)]) == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "bad.bvh" in captured.err and "4 frames" in captured.err


def test_unknown_format_and_missing_file_exit_1(capsys, tmp_path):
    junk = tmp_path / "notes.txt"
    junk.write_text("hello")
    assert run(["inspect", str(junk)]) == 1
    assert "unknown motion format" in capsys.readouterr().err
    assert run(["inspect", str(tmp_path / "missing.bvh")]) == 1
    assert "cannot read" in capsys.readouterr().err


def test_amc_without_any_asf_nearby_names_the_flag(capsys, tmp_path):
    alone = tmp_path / "clips" / "tiny.amc"
    alone.parent.mkdir()
    alone.write_bytes((DATA / "tiny.amc").read_bytes())
    assert run(["inspect", str(alone)]) == 1
    err = capsys.readouterr().err
    assert "pass --skeleton ASF" in err and "skeleton=" not in err


def test_amc_finds_its_asf_beside_it_as_import_does(capsys):
    assert run(["inspect", str(DATA / "tiny.amc"), "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["format"] == "amc"
    assert f"skeleton: {DATA / 'tiny.asf'}" in captured.err


def test_amc_finds_an_hdm05_style_asf_in_a_sibling_folder(capsys, tmp_path):
    (tmp_path / "asf").mkdir()
    (tmp_path / "squat").mkdir()
    (tmp_path / "asf" / "HDM_bd.asf").write_bytes((DATA / "tiny.asf").read_bytes())
    (tmp_path / "asf" / "HDM_b.asf").write_text(":version 1.10\n")  # shorter prefix: not chosen
    amc = tmp_path / "squat" / "HDM_bd_squat_001_120.amc"
    amc.write_bytes((DATA / "tiny.amc").read_bytes())
    assert run(["inspect", str(amc)]) == 0
    assert f"skeleton: {tmp_path / 'asf' / 'HDM_bd.asf'}" in capsys.readouterr().err


def test_option_errors_name_the_flags_not_the_keyword_arguments(capsys):
    assert run(["inspect", str(DATA / "tiny.amc"), "--units", "cm"]) == 1
    err = capsys.readouterr().err
    assert "--units and --up-axis apply to BVH files only" in err and "units=" not in err
    assert run(["inspect", str(DATA / "tiny.bvh"), "--fps", "-3"]) == 1
    err = capsys.readouterr().err
    assert "--fps -3.0: " in err and "fps=" not in err


def test_through_the_kinemetric_command(capsys):
    from kinemetric.cli import main

    assert main(["inspect", str(DATA / "tiny.bvh"), "--json", "--units", "m"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["units"] == "m" and info["diagnostics"] == []


def test_an_unmappable_skeleton_says_what_a_file_user_can_do(capsys):
    # The reader's keyword (mapping=) is no option of the CLI or of the HTTP API.
    assert run(["inspect", str(DATA / "tiny.bvh")]) == 0
    out = capsys.readouterr().out
    assert "rename the joints after a supported naming (README, 'Motion formats')" in out
