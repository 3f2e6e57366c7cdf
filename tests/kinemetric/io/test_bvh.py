"""BVH reader: channels, FK against independent references, units, axes, errors, speed."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from kinemetric.errors import BVHParseError
from kinemetric.io.bvh import read_bvh, read_bvh_text, write_bvh

from .helpers import (
    ROOT6,
    ROT_XYZ,
    TINY_BVH,
    BVHJoint,
    body_bvh,
    body_joints,
    bvh_text,
)


def reference_fk(text: str) -> tuple[list[str], np.ndarray]:
    """Per-frame, per-joint FK with scipy rotations: an implementation independent of the reader.

    Position channels replace the offset component; rotation channels compose intrinsically in
    the listed order (scipy's upper-case sequence). End Sites are skipped. Units as in the file.
    """
    tokens = text.split()
    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    channels: list[list[str]] = []
    stack: list[int] = []
    i = 1
    while tokens[i] != "MOTION":
        tok = tokens[i]
        if tok in ("ROOT", "JOINT"):
            names.append(tokens[i + 1])
            parents.append(stack[-1] if stack else -1)
            offsets.append(np.zeros(3))  # set by the joint's OFFSET line
            channels.append([])
            stack.append(len(names) - 1)
            i += 3
        elif tok == "End":
            stack.append(-1)
            i += 3
        elif tok == "OFFSET":
            if stack[-1] >= 0:
                offsets[stack[-1]] = np.array([float(t) for t in tokens[i + 1 : i + 4]])
            i += 4
        elif tok == "CHANNELS":
            n = int(tokens[i + 1])
            channels[stack[-1]] = tokens[i + 2 : i + 2 + n]
            i += 2 + n
        elif tok == "}":
            stack.pop()
            i += 1
        else:
            raise AssertionError(tok)
    n_frames = int(tokens[i + 2])
    data = np.array(tokens[i + 6 :], dtype=float).reshape(n_frames, -1)
    out = np.zeros((n_frames, len(names), 3))
    for f in range(n_frames):
        col = 0
        world_rot: list[Rotation] = []
        for j in range(len(names)):
            t = offsets[j].copy()
            axes, angles = "", []
            for ch in channels[j]:
                if ch.endswith("position"):
                    t["XYZ".index(ch[0])] = data[f, col]
                else:
                    axes += ch[0]
                    angles.append(data[f, col])
                col += 1
            local = Rotation.from_euler(axes, angles, degrees=True) if axes else Rotation.identity()
            p = parents[j]
            if p < 0:
                out[f, j] = t
                world_rot.append(local)
            else:
                out[f, j] = out[f, p] + world_rot[p].apply(t)
                world_rot.append(world_rot[p] * local)
    return names, out


def test_tiny_file_skeleton_channels_and_rate():
    motion = read_bvh(TINY_BVH, path="tiny.bvh")
    assert motion.joint_names == ("Hips", "Spine", "Head", "LeftLeg")  # End Sites are not joints
    assert motion.parents == (-1, 0, 1, 0)
    assert motion.positions.shape == (3, 4, 3)
    assert motion.fps == 25.0
    assert motion.format == "bvh" and motion.name == "tiny.bvh"
    assert motion.channel_orders == {"Hips": "ZXY", "Spine": "XYZ", "Head": "YXZ", "LeftLeg": "ZYX"}
    assert motion.source_units == "cm" and motion.up_axis == "y"
    assert any("centimetres" in d for d in motion.diagnostics)


def test_tiny_file_rest_frame_by_hand():
    motion = read_bvh(TINY_BVH, units="cm")
    expected = [[0, 0.9, 0], [0, 1.1, 0], [0, 1.4, 0], [0.1, 0.9, 0]]
    np.testing.assert_allclose(motion.positions[0], expected, atol=1e-12)


def test_tiny_file_matches_independent_fk():
    names, ref = reference_fk(TINY_BVH.decode())
    motion = read_bvh(TINY_BVH, units="cm")
    assert list(motion.joint_names) == names
    np.testing.assert_allclose(motion.positions, ref * 0.01, rtol=0, atol=1e-12)


def test_position_channels_replace_the_offset_on_non_root_joints():
    # Frame 1 of tiny.bvh gives Head the position channels (1, 29, 2) instead of its offset.
    motion = read_bvh(TINY_BVH, units="cm")
    spine_to_head = motion.positions[1, 2] - motion.positions[1, 1]
    assert np.linalg.norm(spine_to_head) == pytest.approx(np.linalg.norm([1, 29, 2]) * 0.01)


def test_single_frame_parses():
    text = TINY_BVH.decode().replace("Frames: 3", "Frames: 1").split("\n")
    one = "\n".join(text[: text.index("Frame Time: 0.04") + 2])
    motion = read_bvh_text(one, units="cm")
    assert motion.n_frames == 1


def test_several_roots_are_separate_trees():
    joints = [
        BVHJoint("A", -1, (0, 0, 0), ROOT6),
        BVHJoint("A1", 0, (0, 10, 0), ROT_XYZ, end_site=(0, 5, 0)),
        BVHJoint("B", -1, (100, 0, 0), ("Xposition", "Yposition", "Zposition")),
        BVHJoint("B1", 2, (0, -10, 0), ROT_XYZ, end_site=(0, -5, 0)),
    ]
    values = np.zeros((2, 15))
    values[:, 9:12] = [[50, 0, 0], [60, 0, 0]]
    motion = read_bvh_text(bvh_text(joints, values), units="cm")
    assert motion.parents == (-1, 0, -1, 2)
    np.testing.assert_allclose(motion.positions[:, 3], [[0.5, -0.1, 0], [0.6, -0.1, 0]], atol=1e-12)


@pytest.mark.parametrize(
    ("scale", "unit"), [(0.01, "m"), (1 / 2.54, "inch"), (1.0, "cm"), (10.0, "mm")]
)
def test_length_unit_is_guessed_from_skeleton_size(scale, unit):
    joints = body_joints("mixamo")
    for j in joints:
        j.offset = tuple(v * scale for v in j.offset)
        if j.end_site is not None:
            j.end_site = tuple(v * scale for v in j.end_site)
    values = np.zeros((1, sum(len(j.channels) for j in joints)))
    values[0, :3] = [0.0, 95.0 * scale, 0.0]
    motion = read_bvh_text(bvh_text(joints, values))
    assert motion.source_units == unit
    assert any("guessed" in d for d in motion.diagnostics)
    # Whatever the file unit, the hips stand about 0.95 m high (inches: 0.95 m within 1 %).
    assert motion.positions[0, 0, 1] == pytest.approx(0.95, rel=0.01)


def test_given_units_are_not_a_diagnostic():
    motion = read_bvh(TINY_BVH, units="m")
    assert motion.source_units == "m" and not motion.diagnostics
    assert motion.positions[0, 0, 1] == pytest.approx(90.0)


def _z_up(joints: list[BVHJoint]) -> list[BVHJoint]:
    def conv(v):
        return None if v is None else (v[0], -v[2], v[1])

    return [
        BVHJoint(j.name, j.parent, conv(j.offset), j.channels, conv(j.end_site)) for j in joints
    ]


def test_z_up_file_is_detected_and_converted():
    joints = body_joints("bandai")
    n_ch = sum(len(j.channels) for j in joints)
    values = np.zeros((5, n_ch))
    path_y = np.stack([np.linspace(0, 40, 5), np.full(5, 95.0), np.linspace(0, 80, 5)], axis=1)
    values[:, :3] = path_y
    y_up = read_bvh_text(bvh_text(joints, values), units="cm")
    values_z = values.copy()
    values_z[:, :3] = np.stack([path_y[:, 0], -path_y[:, 2], path_y[:, 1]], axis=1)
    z_up = read_bvh_text(bvh_text(_z_up(joints), values_z), units="cm")
    assert z_up.up_axis == "z" and y_up.up_axis == "y"
    assert any("Z" in d for d in z_up.diagnostics)
    np.testing.assert_allclose(z_up.positions, y_up.positions, atol=1e-12)
    kept = read_bvh_text(bvh_text(_z_up(joints), values_z), units="cm", up_axis="y")
    assert kept.up_axis == "y" and not np.allclose(kept.positions, y_up.positions)


def test_fps_snaps_rounded_frame_time():
    text = TINY_BVH.decode().replace("Frame Time: 0.04", "Frame Time: 0.0333333")
    assert read_bvh_text(text, units="cm").fps == 30.0
    text = TINY_BVH.decode().replace("Frame Time: 0.04", "Frame Time: 0.007")
    assert read_bvh_text(text, units="cm").fps == pytest.approx(1 / 0.007)


def test_crlf_and_latin1_names():
    text = TINY_BVH.decode().replace("LeftLeg", "Gelenk_\xe4").replace("\n", "\r\n")
    motion = read_bvh(text.encode("latin-1"), units="cm")
    assert motion.joint_names[-1] == "Gelenk_\xe4"


# ------------------------------------------------------------------------ independent library


ORDERS = ["".join(p) for p in itertools.permutations("XYZ")]


@st.composite
def random_skeletons(draw):
    """A random tree with a random rotation order (and sometimes positions) per joint."""
    n_joints = draw(st.integers(1, 7))
    joints = []
    for j in range(n_joints):
        parent = -1 if j == 0 else draw(st.integers(0, j - 1))
        order = draw(st.sampled_from(ORDERS))
        rotations = tuple(f"{a}rotation" for a in order[: draw(st.integers(0, 3))])
        positions = ("Xposition", "Yposition", "Zposition") if j == 0 or draw(st.booleans()) else ()
        channels = positions + rotations if draw(st.booleans()) else rotations + positions
        offset = tuple(draw(st.floats(-50, 50)) for _ in range(3))
        joints.append(BVHJoint(f"j{j}", parent, offset, channels, end_site=(0.0, 5.0, 0.0)))
    n_frames = draw(st.integers(1, 4))
    n_channels = sum(len(j.channels) for j in joints)
    values = np.array(
        draw(
            st.lists(
                st.floats(-180, 180), min_size=n_frames * n_channels, max_size=n_frames * n_channels
            )
        )  # fmt: skip
    ).reshape(n_frames, n_channels)
    return joints, values


@settings(max_examples=60, deadline=None)
@given(skeleton=random_skeletons())
def test_written_random_skeleton_reads_back_as_independent_fk(skeleton):
    joints, values = skeleton
    text = bvh_text(joints, values)
    names, ref = reference_fk(text)
    motion = read_bvh_text(text, units="m", up_axis="y")
    assert list(motion.joint_names) == names
    assert motion.channel_orders == {
        j.name: "".join(c[0] for c in j.channels if c.endswith("rotation")) for j in joints
    }
    np.testing.assert_allclose(motion.positions, ref, rtol=0, atol=1e-9)


@pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")  # bvhio's own import of glm
@pytest.mark.parametrize("naming", ["mixamo", "bandai"])
def test_generated_bodies_agree_with_bvhio(tmp_path, naming):
    import bvhio  # the dev extra: a missing install fails, it does not skip

    data = body_bvh(naming, n_frames=6, seed=3)
    path = tmp_path / "body.bvh"
    path.write_bytes(data)
    motion = read_bvh(data, units="cm")
    ref = _bvhio_positions(bvhio, path, motion) * 0.01
    scale = np.abs(ref).max()
    assert np.abs(motion.positions - ref).max() <= 1e-6 * scale


def _bvhio_positions(bvhio, path, motion) -> np.ndarray:
    root = bvhio.readAsHierarchy(str(path))
    joints = {j.Name: j for j, _, _ in root.layout()}
    out = np.zeros(motion.positions.shape)
    for f in range(motion.n_frames):
        root.loadPose(f, recursive=True)
        for k, name in enumerate(motion.joint_names):
            out[f, k] = list(joints[name].PositionWorld)
    return out


@pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")
@pytest.mark.realdata
def test_bandai_dash_agrees_with_bvhio_and_keeps_joint_root_motion(bandai_dash):
    import bvhio  # the dev extra: a missing install fails, it does not skip

    motion = read_bvh(bandai_dash.read_bytes(), path=str(bandai_dash))
    assert motion.source_units == "cm"
    ref = _bvhio_positions(bvhio, bandai_dash, motion) * 0.01
    assert np.abs(motion.positions - ref).max() <= 1e-6 * np.abs(ref).max()
    # joint_Root carries the dash: the hips travel more than 2 m forward in 20 frames.
    hips = motion.positions[:, motion.joint_names.index("Hips")]
    assert np.linalg.norm(hips[-1, [0, 2]] - hips[0, [0, 2]]) > 2.0


@pytest.mark.realdata
def test_bandai_dash_matches_independent_fk(bandai_dash):
    text = bandai_dash.read_text()
    names, ref = reference_fk(text)
    motion = read_bvh_text(text, units="cm")
    assert list(motion.joint_names) == names
    np.testing.assert_allclose(motion.positions, ref * 0.01, rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------------ errors


def _bad(text: str) -> BVHParseError:
    with pytest.raises(BVHParseError) as info:
        read_bvh_text(text, path="bad.bvh", units="cm")
    err = info.value
    assert err.path == "bad.bvh"
    return err


TINY = TINY_BVH.decode()
MOTION_LINE = TINY.split("\n").index("MOTION") + 1


def test_truncated_motion_reports_the_end():
    text = TINY.rsplit("\n", 2)[0] + "\n"  # drop the last frame line
    err = _bad(text)
    assert "3 frames" in err.message and "2 lines" in err.message
    assert err.line is not None and err.line >= MOTION_LINE


def test_wrong_channel_count_names_the_line():
    lines = TINY.split("\n")
    lines[MOTION_LINE + 3] = lines[MOTION_LINE + 3] + " 7"  # the second frame
    err = _bad("\n".join(lines))
    assert err.line == MOTION_LINE + 4 and err.frame == 1
    assert "expected 18 channel values, got 19" in err.message


def test_bad_number_names_line_and_value():
    text = TINY.replace("5 91 -2", "5 9x1 -2")
    err = _bad(text)
    assert (
        err.line == MOTION_LINE + 4 and "'9x1'" in err.message and "channel value 2" in err.message
    )


@pytest.mark.parametrize("word", ["nan", "inf", "-Infinity"])
def test_non_finite_values_are_errors(word):
    err = _bad(TINY.replace("10 92 -4", f"10 {word} -4"))
    assert err.line == MOTION_LINE + 5 and "not finite" in err.message


def test_zero_frames_is_an_error():
    text = TINY.split("Frames: 3")[0] + "Frames: 0\nFrame Time: 0.04\n"
    assert "at least one frame" in _bad(text).message


def test_more_frames_than_declared_is_an_error():
    err = _bad(TINY.replace("Frames: 3", "Frames: 2"))
    assert "more frame lines" in err.message and err.line == MOTION_LINE + 5


@pytest.mark.parametrize(
    ("old", "new", "fragment"),
    [
        ("HIERARCHY", "HIERARCH", "expected 'HIERARCHY'"),
        ("MOTION", "MOTIONS", "no MOTION section"),
        ("Frame Time: 0.04", "Frame Time: 0", "between 0.1 and 10000 fps"),
        ("Frame Time: 0.04", "Frame Time: fast", "seconds per frame"),
        ("Frames: 3", "Frames: three", "whole number"),
        (
            "CHANNELS 3 Xrotation Yrotation Zrotation",
            "CHANNELS 3 Xrotation Yrotation",
            "channel names",
        ),
        (
            "CHANNELS 3 Xrotation Yrotation Zrotation",
            "CHANNELS 3 Xrotation Xrotation Zrotation",
            "twice",
        ),
        (
            "CHANNELS 3 Xrotation Yrotation Zrotation",
            "CHANNELS 9 Xrotation Yrotation Zrotation",
            "0-6",
        ),
        (
            "CHANNELS 3 Xrotation Yrotation Zrotation",
            "CHANNELS 3 Xrotation Wrotation Zrotation",
            "channel names",
        ),
        ("OFFSET 0 20 0", "OFFSET 0 twenty 0", "expected a number"),
        ("OFFSET 0 20 0", "OFFSET 0 nan 0", "not finite"),
        ("JOINT LeftLeg", "JOINT Spine", "used twice"),
        ("JOINT LeftLeg", "ROOT LeftLeg", "ROOT inside"),
        ("JOINT Spine\n", "JOINT\n", "joint name"),
        ("End Site", "End", "expected 'Site'"),
    ],
)
def test_header_errors_name_the_line(old, new, fragment):
    assert old in TINY
    text = TINY.replace(old, new, 1)
    err = _bad(text)
    assert fragment in err.message
    assert err.line is not None and 1 <= err.line <= text.count("\n") + 1


def test_unclosed_block_is_an_error():
    lines = TINY.split("\n")
    closing = max(i for i, line in enumerate(lines) if line == "}")
    err = _bad("\n".join(lines[:closing] + lines[closing + 1 :]))
    assert "not closed" in err.message and "Hips" in err.message


def test_huge_frame_count_fails_fast_without_allocating():
    import tracemalloc

    text = TINY.replace("Frames: 3", "Frames: 1000000000")
    tracemalloc.start()
    try:
        err = _bad(text)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert "1000000000 frames" in err.message
    assert peak < 1_000_000


def test_read_bvh_wants_bytes():
    with pytest.raises(TypeError):
        read_bvh("HIERARCHY")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------- speed


def test_one_megabyte_file_parses_fast(record_property):
    rng = np.random.default_rng(1)
    joints = body_joints("bandai")
    n_ch = sum(len(j.channels) for j in joints)
    # 6 significant digits, like exporters write: about 1 MB of motion data.
    values = np.round(rng.uniform(-90, 90, size=(1900, n_ch)), 4)
    text = bvh_text(joints, values)
    data = text.encode()
    assert 0.9e6 < len(data) < 1.5e6
    times = []
    for _ in range(5):
        start = time.process_time()  # CPU time: other work on the shared machine adds less
        motion = read_bvh(data, units="cm")
        times.append(time.process_time() - start)
    assert motion.n_frames == 1900
    # Target 50 ms on one free core; the bound leaves room for a loaded shared machine but
    # fails for a per-frame Python loop (over a second here).
    record_property("bvh_1mb_parse_fk_ms", round(float(np.median(times)) * 1e3, 1))
    assert np.median(times) < 0.2, times


def _chain_fk(offsets, rotations, root):
    """World positions of a chain 0 -> 1 -> 2, frame by frame with numpy: (n_frames, 3, 3)."""
    out = []
    for rot, r0 in zip(rotations, root, strict=True):
        world, pos = [rot[0]], [r0]
        for j in (1, 2):
            pos.append(pos[j - 1] + world[j - 1] @ offsets[j])
            world.append(world[j - 1] @ rot[j])
        out.append(pos)
    return np.array(out)


@pytest.mark.parametrize(("units", "order"), [("cm", "ZXY"), ("m", "YZX"), ("cm", "XYZ")])
def test_written_bvh_reads_back_to_the_forward_kinematics(units, order):
    rng = np.random.default_rng(3)
    offsets = np.array([[0.0, 0.0, 0.0], [0.0, 0.45, 0.0], [0.1, 0.4, 0.05]])
    rotations = Rotation.random(5 * 3, random_state=4).as_matrix().reshape(5, 3, 3, 3)
    root = rng.uniform(-1.0, 1.0, size=(5, 3))
    text = write_bvh(
        ("a", "b", "c"),
        (-1, 0, 1),
        offsets,
        rotations,
        root,
        50.0,
        channel_orders={"a": order, "b": order},
        end_sites={"c": np.array([0.0, 0.2, 0.0])},
        units=units,
    )
    motion = read_bvh_text(text, path="written.bvh", units=units, up_axis="y")
    assert motion.joint_names == ("a", "b", "c") and motion.fps == 50.0
    assert motion.channel_orders == {"a": order, "b": order, "c": "ZXY"}
    np.testing.assert_allclose(motion.positions, _chain_fk(offsets, rotations, root), atol=1e-6)


def test_write_bvh_refuses_bad_units_orders_and_roots():
    args = (
        ("a", "b"),
        (-1, 0),
        np.zeros((2, 3)),
        np.tile(np.eye(3), (1, 2, 1, 1)),
        np.zeros((1, 3)),
    )
    with pytest.raises(ValueError, match="units='mm'"):
        write_bvh(*args, 30.0, units="mm")
    with pytest.raises(ValueError, match="channel order 'XXY' of b"):
        write_bvh(*args, 30.0, channel_orders={"b": "XXY"})
    with pytest.raises(ValueError, match="one root"):
        write_bvh(("a", "b"), (-1, -1), *args[2:], 30.0)
