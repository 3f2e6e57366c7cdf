"""load_motion: sources, dispatch by content, skeletons, fps and names."""

from __future__ import annotations

import numpy as np
import pytest

from kinemetric.errors import AMCParseError, BVHParseError, C3DParseError, FormatError
from kinemetric.io import load_motion
from kinemetric.io.joints import write_joint_array_json, write_joint_array_npz
from kinemetric.io.motion import Motion
from kinemetric.io.skeleton import CANONICAL_JOINTS, CANONICAL_PARENTS, to_canonical

from .helpers import DATA, TINY_AMC, TINY_ASF, TINY_BVH
from .synth_files import STANDING_PIG, moving, write_c3d


def test_path_and_bytes_give_the_same_motion():
    from_path = load_motion(DATA / "tiny.bvh")
    from_bytes = load_motion(TINY_BVH)
    np.testing.assert_array_equal(from_path.positions, from_bytes.positions)
    assert from_path.name == "tiny.bvh" and from_bytes.name is None
    assert load_motion(str(DATA / "tiny.bvh")).name == "tiny.bvh"
    assert load_motion(TINY_BVH, name="walk").name == "walk"


def test_format_is_told_by_content_not_extension(tmp_path):
    path = tmp_path / "misnamed.amc"
    path.write_bytes(TINY_BVH)
    assert load_motion(path).format == "bvh"


def test_amc_with_skeleton_path_or_bytes():
    by_path = load_motion(DATA / "tiny.amc", skeleton=DATA / "tiny.asf", fps=60)
    by_bytes = load_motion(TINY_AMC, "amc", TINY_ASF)
    np.testing.assert_array_equal(by_path.positions, by_bytes.positions)
    assert by_path.fps == 60.0 and by_bytes.fps == 120.0
    assert any("120 fps" in d for d in by_bytes.diagnostics)


def test_amc_without_skeleton_is_an_error():
    with pytest.raises(AMCParseError) as info:
        load_motion(DATA / "tiny.amc")
    assert "skeleton=" in info.value.message and info.value.path.endswith("tiny.amc")


def test_asf_alone_is_not_a_clip():
    with pytest.raises(FormatError) as info:
        load_motion(TINY_ASF)
    assert "skeleton" in info.value.message


def test_unknown_format_name_and_content():
    with pytest.raises(FormatError):
        load_motion(TINY_BVH, format="fbx")
    with pytest.raises(FormatError):
        load_motion(b"not a motion")


def test_forced_format_uses_that_parser():
    with pytest.raises(BVHParseError):
        load_motion(TINY_AMC, format="bvh")


def test_fps_override_of_a_bvh_is_a_diagnostic():
    motion = load_motion(TINY_BVH, fps=50)
    assert motion.fps == 50.0
    assert any("overrides" in d for d in motion.diagnostics)
    assert load_motion(TINY_BVH, fps=np.int64(30)).fps == 30.0
    for bad in (-1, 0, float("nan"), float("inf"), "fast"):
        with pytest.raises(ValueError):
            load_motion(TINY_BVH, fps=bad)


def test_bvh_units_and_up_axis_arguments():
    assert load_motion(TINY_BVH, units="m").positions[0, 0, 1] == pytest.approx(90.0)
    assert load_motion(TINY_BVH, up_axis="y").up_axis == "y"
    with pytest.raises(ValueError):
        load_motion(TINY_AMC, skeleton=TINY_ASF, units="cm")


def test_joint_arrays_dispatch_and_map_to_themselves():
    positions = np.random.default_rng(0).normal(size=(4, 15, 3))
    motion = Motion(positions, CANONICAL_JOINTS, CANONICAL_PARENTS, 30.0, "joints")
    for data in (write_joint_array_npz(motion), write_joint_array_json(motion)):
        loaded = load_motion(data)
        assert loaded.format == "joints"
        canonical = to_canonical(loaded)
        assert canonical.mapping == {c: c for c in CANONICAL_JOINTS}
        np.testing.assert_allclose(canonical.positions, positions)


def test_c3d_dispatches_to_the_c3d_reader():
    data = write_c3d(moving(STANDING_PIG, 5))
    motion = load_motion(data, name="walk.c3d")
    assert motion.format == "c3d" and motion.n_frames == 5
    canonical = to_canonical(motion)
    assert canonical.positions.shape == (5, 15, 3)
    # C3D joints are marker-group centres: the mapping describes each group.
    assert "LFHD" in canonical.mapping["head"] and "LWRA" in canonical.mapping["lwri"]
    with pytest.raises(C3DParseError):
        load_motion(data[:600], format="c3d")


def test_missing_file_raises_os_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_motion(tmp_path / "nope.bvh")


def test_source_type_is_checked():
    with pytest.raises(TypeError):
        load_motion(12)  # type: ignore[arg-type]
