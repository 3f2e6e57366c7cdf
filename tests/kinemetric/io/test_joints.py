from __future__ import annotations

import io
import json
import struct
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kinemetric.errors import JointArrayParseError
from kinemetric.io.joints import (
    read_joint_array,
    write_joint_array_json,
    write_joint_array_npz,
)
from kinemetric.io.motion import Motion

NAMES = ("root", "spine", "head", "arm")
PARENTS = (-1, 0, 1, 1)


def _motion(n_frames: int = 5, seed: int = 0) -> Motion:
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(n_frames, len(NAMES), 3))
    return Motion(pos, NAMES, PARENTS, 120.0, "joints")


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _valid_arrays(n_frames: int = 3) -> dict:
    return {
        "positions": np.arange(n_frames * 4 * 3, dtype=float).reshape(n_frames, 4, 3),
        "joint_names": np.array(NAMES),
        "parents": np.array(PARENTS),
        "fps": np.float64(30),
    }


@pytest.mark.parametrize("writer", [write_joint_array_npz, write_joint_array_json])
def test_round_trip_is_exact(writer):
    motion = _motion()
    back = read_joint_array(writer(motion), path="clip.x")
    np.testing.assert_array_equal(back.positions, motion.positions)
    assert back.joint_names == NAMES
    assert back.parents == PARENTS
    assert back.fps == 120.0
    assert back.format == "joints"
    assert back.name == "clip.x"
    assert back.source_units == "m" and back.up_axis == "y"


def test_npz_units_and_z_up_are_converted_to_metres_y_up():
    arrays = _valid_arrays(1)
    arrays["positions"] = np.array([[[10.0, 20.0, 30.0]] * 4])
    arrays["units"] = np.asarray("mm")
    arrays["up_axis"] = np.asarray("z")
    motion = read_joint_array(_npz(**arrays))
    np.testing.assert_allclose(motion.positions[0, 0], [0.01, 0.03, -0.02])
    assert motion.source_units == "mm" and motion.up_axis == "z"


def test_json_cm_units():
    doc = {
        "positions": [[[100, 0, 0]]],
        "joint_names": ["root"],
        "parents": [-1],
        "fps": 30,
        "units": "cm",
    }
    motion = read_joint_array(json.dumps(doc).encode())
    np.testing.assert_allclose(motion.positions, [[[1.0, 0.0, 0.0]]])


def test_z_up_conversion_keeps_handedness():
    # x, y, z unit vectors in a Z-up file; after conversion the triple must stay right-handed.
    doc = {
        "positions": [[[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]],
        "joint_names": list(NAMES),
        "parents": list(PARENTS),
        "fps": 30,
        "up_axis": "z",
    }
    p = read_joint_array(json.dumps(doc).encode()).positions[0]
    ex, ey, ez = p[1], p[2], p[3]
    np.testing.assert_allclose(ez, [0, 1, 0])  # file's up becomes +Y
    np.testing.assert_allclose(np.cross(ex, ey), ez)


def test_unordered_acyclic_parents_are_reordered():
    doc = {
        "positions": [[[2, 0, 0], [0, 0, 0], [1, 0, 0]]],
        "joint_names": ["hand", "root", "elbow"],
        "parents": [2, -1, 1],
        "fps": 30,
    }
    motion = read_joint_array(json.dumps(doc).encode())
    assert motion.joint_names == ("root", "elbow", "hand")
    assert motion.parents == (-1, 0, 1)
    np.testing.assert_array_equal(motion.positions[0, :, 0], [0, 1, 2])
    assert motion.diagnostics


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"parents": [1, 2, 0, -1]}, "cycle"),
        ({"parents": [-1, 0, 7, 1]}, "parent of joint 2"),
        ({"parents": [-1, 1, 1, 1]}, "parent of joint 1"),
        ({"parents": [-1, 0, 1]}, "3 entries for 4 joints"),
        ({"joint_names": ["a", "b", "c"]}, "3 names for 4 joints"),
        ({"joint_names": ["a", "a", "b", "c"]}, "appears twice"),
        ({"fps": 0}, "fps"),
        ({"fps": -3}, "fps"),
        ({"fps": "30"}, "fps"),
        ({"positions": []}, "shape"),
        ({"positions": [[[0, 0]] * 4]}, "shape"),
        ({"positions": [[[0, 0, 0]] * 4, [[0, 0, 0]] * 3]}, "rectangular"),
        ({"units": "inch"}, "units"),
        ({"up_axis": "x"}, "up_axis"),
        ({"parents": [-1, 0, 1.5, 1]}, "integers"),
    ],
)
def test_json_invalid_values_raise(change, message):
    doc = {
        "positions": [[[0, 0, 0]] * 4],
        "joint_names": list(NAMES),
        "parents": list(PARENTS),
        "fps": 30,
    }
    doc.update(change)
    with pytest.raises(JointArrayParseError, match=message) as info:
        read_joint_array(json.dumps(doc).encode(), path="bad.json")
    assert info.value.path == "bad.json"
    assert str(info.value).startswith("bad.json: ")


def test_json_non_finite_positions_name_line_and_column():
    text = (
        b'{"positions": [[[0,0,0]],[[NaN,0,0]]], "joint_names": ["r"], "parents": [-1], "fps": 30}'
    )
    with pytest.raises(JointArrayParseError, match="'NaN' is not finite") as info:
        read_joint_array(text)
    assert (info.value.line, info.value.column) == (1, 28)


def test_json_syntax_error_has_line_and_column():
    with pytest.raises(JointArrayParseError) as info:
        read_joint_array(b'{"positions":\n [1,,2]}', path="x.json")
    assert info.value.line == 2 and info.value.column is not None


def test_missing_key_is_named():
    with pytest.raises(JointArrayParseError, match="parents"):
        read_joint_array(_npz(**{k: v for k, v in _valid_arrays().items() if k != "parents"}))


def test_unknown_bytes_raise():
    with pytest.raises(JointArrayParseError, match="not a joint-array"):
        read_joint_array(b"HIERARCHY\nROOT Hips")


def test_npz_object_arrays_are_refused_without_unpickling():
    arrays = _valid_arrays()
    arrays["joint_names"] = np.array(list(NAMES), dtype=object)
    with pytest.raises(JointArrayParseError, match="object dtype"):
        read_joint_array(_npz(**arrays))


def test_npz_header_claiming_huge_shape_is_refused_before_allocation():
    arrays = _valid_arrays()
    good = _npz(**arrays)
    # Rewrite positions.npy with a header that claims 10**9 frames but keep the small payload.
    src = zipfile.ZipFile(io.BytesIO(good))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            raw = src.read(info)
            if info.filename == "positions.npy":
                header = {"descr": "<f8", "fortran_order": False, "shape": (10**9, 4, 3)}
                hbuf = io.BytesIO()
                np.lib.format.write_array_header_1_0(hbuf, header)
                raw = hbuf.getvalue() + raw[128:]
            dst.writestr(info.filename, raw)
    with pytest.raises(JointArrayParseError, match="holds only"):
        read_joint_array(out.getvalue(), path="crafted.npz")


def test_npz_member_claiming_impossible_decompressed_size_is_refused():
    good = write_joint_array_npz(_motion())
    # Patch the central directory's uncompressed size of the first member to 2**31.
    data = bytearray(good)
    cd = data.rfind(b"PK\x01\x02", 0)
    first_cd = data.find(b"PK\x01\x02")
    assert cd >= 0
    struct.pack_into("<I", data, first_cd + 24, 2**31)
    with pytest.raises(JointArrayParseError):
        read_joint_array(bytes(data))


def test_npz_wrong_dtypes_raise():
    arrays = _valid_arrays()
    arrays["parents"] = np.array(PARENTS, dtype=float)
    with pytest.raises(JointArrayParseError, match="integer"):
        read_joint_array(_npz(**arrays))
    arrays = _valid_arrays()
    arrays["positions"] = arrays["positions"].astype(complex)
    with pytest.raises(JointArrayParseError, match="real numbers"):
        read_joint_array(_npz(**arrays))


def test_npz_accepts_float32_and_fortran_order():
    arrays = _valid_arrays()
    expected = arrays["positions"].copy()
    arrays["positions"] = np.asfortranarray(expected.astype(np.float32))
    motion = read_joint_array(_npz(**arrays))
    np.testing.assert_array_equal(motion.positions, expected)


def test_npz_zero_frames_raise():
    arrays = _valid_arrays()
    arrays["positions"] = np.zeros((0, 4, 3))
    with pytest.raises(JointArrayParseError, match="no frames"):
        read_joint_array(_npz(**arrays))


GOOD_NPZ = write_joint_array_npz(_motion(2))
GOOD_JSON = write_joint_array_json(_motion(2))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    which=st.sampled_from([GOOD_NPZ, GOOD_JSON]),
    cut=st.integers(0, 10_000),
    flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=4),
)
def test_truncated_or_mutated_files_parse_or_raise_parse_error(which, cut, flips):
    data = bytearray(which[: cut % (len(which) + 1)])
    for pos, value in flips:
        if data:
            data[pos % len(data)] = value
    try:
        motion = read_joint_array(bytes(data), path="fuzz")
    except JointArrayParseError as err:
        assert err.path == "fuzz"
    else:
        assert np.isfinite(motion.positions).all()
        assert motion.positions.shape[1] == len(motion.joint_names)


@st.composite
def _forests(draw):
    n_joints = draw(st.integers(1, 8))
    parents = [-1] + [draw(st.integers(-1, j - 1)) for j in range(1, n_joints)]
    n_frames = draw(st.integers(1, 6))
    values = draw(
        st.lists(
            st.floats(-1e3, 1e3, allow_nan=False, width=64),
            min_size=n_frames * n_joints * 3,
            max_size=n_frames * n_joints * 3,
        )
    )
    positions = np.array(values).reshape(n_frames, n_joints, 3)
    fps = draw(st.floats(0.5, 1000.0))
    return Motion(positions, tuple(f"j{i}" for i in range(n_joints)), tuple(parents), fps, "x")


@settings(max_examples=60, deadline=None)
@given(motion=_forests(), encoding=st.sampled_from(["npz", "json"]))
def test_round_trip_property(motion, encoding):
    writer = write_joint_array_npz if encoding == "npz" else write_joint_array_json
    back = read_joint_array(writer(motion))
    np.testing.assert_array_equal(back.positions, motion.positions)
    assert back.parents == motion.parents and back.joint_names == motion.joint_names
    assert back.fps == motion.fps
