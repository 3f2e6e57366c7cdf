"""ASF/AMC reader: units, dof subsets, axis orders, FK against an independent reference, errors."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinemetric.errors import AMCParseError, ASFParseError
from kinemetric.io.asfamc import DEFAULT_AMC_FPS, read_amc, read_asf, write_asf_amc

from .helpers import TINY_AMC, TINY_ASF

ASF_TEXT = TINY_ASF.decode("latin-1")
AMC_TEXT = TINY_AMC.decode("latin-1")


# complexity: an independent reference reader, written straight on purpose
def reference_amc(asf_text: str, amc_text: str) -> dict[str, np.ndarray]:  # noqa: C901
    """Bone start points per frame, written from the CMU convention with scipy, frame by frame.

    Independent of the reader: its own tokenising, extrinsic scipy Euler angles for ``axis XYZ``
    and dofs, recursion over the hierarchy. Only what the test files use (XYZ orders, degrees).
    """
    bones: dict[str, dict[str, Any]] = {}
    parents: dict[str, str] = {}
    children: dict[str, list[str]] = {}
    lines = asf_text.replace("\r", "").split("\n")
    length_unit = 1.0
    section: str | None = None
    current: dict[str, Any] = {}
    for line in lines:
        tok = line.split()
        if not tok:
            continue
        if tok[0].startswith(":"):
            section = tok[0]
            continue
        if section == ":units" and tok[0] == "length":
            length_unit = float(tok[1])
        if section == ":bonedata":
            if tok[0] == "begin":
                current = {"dof": []}
            elif tok[0] == "end":
                bones[current["name"]] = current
            elif tok[0] == "name":
                current["name"] = tok[1]
            elif tok[0] == "direction":
                current["dir"] = np.array(tok[1:4], float)
            elif tok[0] == "length":
                current["len"] = float(tok[1])
            elif tok[0] == "axis":
                current["C"] = Rotation.from_euler("xyz", np.array(tok[1:4], float), degrees=True)
            elif tok[0] == "dof":
                current["dof"] = tok[1:]
        if section == ":hierarchy" and tok[0] not in ("begin", "end"):
            children[tok[0]] = tok[1:]
            for kid in tok[1:]:
                parents[kid] = tok[0]
    frames: list[dict[str, list[float]]] = []
    for line in amc_text.replace("\r", "").split("\n"):
        tok = line.split()
        if not tok or tok[0].startswith((":", "#")):
            continue
        if tok[0].isdigit():
            frames.append({})
        else:
            frames[-1][tok[0]] = [float(t) for t in tok[1:]]
    scale = 0.0254 / length_unit
    out = {name: np.zeros((len(frames), 3)) for name in ["root", *bones]}
    for f, values in enumerate(frames):
        root = values["root"]
        root_rot = Rotation.from_euler("xyz", root[3:6], degrees=True)
        out["root"][f] = np.array(root[:3]) * scale

        def walk(parent_name, parent_rot, parent_end, f=f, values=values):
            for name in children.get(parent_name, []):
                bone = bones[name]
                angles = dict.fromkeys(("rx", "ry", "rz"), 0.0)
                angles.update(zip(bone["dof"], values.get(name, []), strict=True))
                e = Rotation.from_euler(
                    "xyz", [angles["rx"], angles["ry"], angles["rz"]], degrees=True
                )
                rot = parent_rot * bone["C"] * e * bone["C"].inv()
                out[name][f] = parent_end
                end = (
                    parent_end
                    + rot.apply(bone["dir"] / np.linalg.norm(bone["dir"])) * bone["len"] * scale
                )
                walk(name, rot, end)

        walk("root", root_rot, out["root"][f])
    return out


def test_tiny_skeleton_is_read():
    skel = read_asf(TINY_ASF, path="tiny.asf")
    assert skel.name == "tiny" and skel.length_unit == 0.45 and skel.angle_unit == "deg"
    assert skel.root_order == ("TX", "TY", "TZ", "RX", "RY", "RZ")
    assert [b.name for b in skel.bones] == ["lowerback", "lfemur", "head", "ltibia"]
    assert skel.bone("ltibia").dofs == ("rx",) and skel.bone("ltibia").parent == "lfemur"
    np.testing.assert_allclose(skel.bone("lfemur").axis_rad, [0, 0, np.deg2rad(20)])
    assert not skel.diagnostics


def test_tiny_motion_matches_independent_fk():
    motion = read_amc(TINY_AMC, read_asf(TINY_ASF), path="tiny.amc")
    ref = reference_amc(ASF_TEXT, AMC_TEXT)
    assert motion.joint_names == ("root", "lowerback", "lfemur", "head", "ltibia")
    assert motion.parents == (-1, 0, 0, 1, 2)
    for k, name in enumerate(motion.joint_names):
        np.testing.assert_allclose(motion.positions[:, k], ref[name], atol=1e-12, err_msg=name)


def test_units_fps_and_diagnostics():
    motion = read_amc(TINY_AMC, read_asf(TINY_ASF), path="dir/tiny.amc")
    assert motion.fps == DEFAULT_AMC_FPS and motion.name == "tiny.amc"
    assert any("120 fps" in d for d in motion.diagnostics)
    assert motion.source_units == "inch*0.45" and motion.format == "amc"
    # root TY 17 in inches*0.45 is 17 / 0.45 * 0.0254 m
    assert motion.positions[0, 0, 1] == pytest.approx(17 / 0.45 * 0.0254)
    given = read_amc(TINY_AMC, read_asf(TINY_ASF), fps=60.0)
    assert given.fps == 60.0 and not any("fps" in d for d in given.diagnostics)


def test_radians_keyword_and_asf_angle_unit():
    skel = read_asf(TINY_ASF)
    degrees = read_amc(TINY_AMC, skel)
    amc_rad = AMC_TEXT.replace(":DEGREES", ":RADIANS")
    for deg in ("10 -20 30", "5 10 -5", "-30 10 5"):
        rad = " ".join(repr(float(np.deg2rad(float(v)))) for v in deg.split())
        amc_rad = amc_rad.replace(deg, rad)
    amc_rad = amc_rad.replace("head 20", f"head {float(np.deg2rad(20))!r}").replace(
        "ltibia 45", f"ltibia {float(np.deg2rad(45))!r}"
    )
    amc_rad = amc_rad.replace("0 90 0", f"0 {float(np.deg2rad(90))!r} 0")
    amc_rad = amc_rad.replace("lfemur -90 0 0", f"lfemur {float(np.deg2rad(-90))!r} 0 0")
    amc_rad = amc_rad.replace("ltibia 90", f"ltibia {float(np.deg2rad(90))!r}")
    radians = read_amc(amc_rad.encode("latin-1"), skel)
    np.testing.assert_allclose(radians.positions, degrees.positions, atol=1e-12)


def test_axis_order_and_dof_order_are_honoured():
    # The same bone written with dofs listed as "rz rx ry" and values permuted: same motion.
    asf = ASF_TEXT.replace(
        "name lfemur\n     direction 0.34202 -0.939693 0\n     length 18\n     axis 0 0 20  XYZ\n"
        "    dof rx ry rz",
        "name lfemur\n     direction 0.34202 -0.939693 0\n     length 18\n     axis 0 0 20  XYZ\n"
        "    dof rz rx ry",
    )
    assert asf != ASF_TEXT
    amc = AMC_TEXT.replace("lfemur -30 10 5", "lfemur 5 -30 10").replace(
        "lfemur -90 0 0", "lfemur 0 -90 0"
    )
    a = read_amc(TINY_AMC, read_asf(TINY_ASF))
    b = read_amc(amc.encode("latin-1"), read_asf(asf))
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-12)
    # A ZYX axis order (Z applied first) differs from XYZ once the angles are not zero.
    zyx = read_asf(ASF_TEXT.replace("axis 0 0 20  XYZ", "axis 30 0 20  ZYX"))
    xyz = read_asf(ASF_TEXT.replace("axis 0 0 20  XYZ", "axis 30 0 20  XYZ"))
    assert not np.allclose(read_amc(TINY_AMC, zyx).positions, read_amc(TINY_AMC, xyz).positions)


def test_bone_lengths_are_constant_in_tiny_motion():
    motion = read_amc(TINY_AMC, read_asf(TINY_ASF))
    femur = np.linalg.norm(motion.positions[:, 4] - motion.positions[:, 2], axis=1)
    np.testing.assert_allclose(femur, 18 / 0.45 * 0.0254, rtol=1e-12)


def test_latin1_header_and_mixed_line_endings_are_read():
    assert b"\xe4" in TINY_AMC and b"\r\n" in TINY_AMC and b"1\n" in TINY_AMC
    assert read_amc(TINY_AMC, read_asf(TINY_ASF)).n_frames == 3


# ------------------------------------------------------------------------------------ errors


def _amc_error(text: str) -> AMCParseError:
    with pytest.raises(AMCParseError) as info:
        read_amc(text.encode("latin-1"), read_asf(TINY_ASF), path="bad.amc")
    assert info.value.path == "bad.amc"
    return info.value


def test_frame_gap_names_the_frame():
    err = _amc_error(AMC_TEXT.replace("\n3\n", "\n4\n"))
    assert err.frame == 4 and "expected 3" in err.message and err.line is not None


def test_frame_repeat_names_the_frame():
    err = _amc_error(AMC_TEXT.replace("\n3\n", "\n2\n"))
    assert err.frame == 2 and "repeats" in err.message


def test_missing_bone_names_frame_and_bone():
    err = _amc_error(AMC_TEXT.replace("head 20\r\n", ""))
    assert err.frame == 2 and "'head'" in err.message and "missing" in err.message


def test_missing_bone_in_last_frame():
    err = _amc_error(AMC_TEXT.replace("ltibia 90\r\n", ""))
    assert err.frame == 3 and "'ltibia'" in err.message


@pytest.mark.parametrize(
    ("old", "new", "fragment", "frame"),
    [
        ("lfemur -30 10 5", "lfemur -30 10", "expects 3 values, got 2", 2),
        ("lfemur -30 10 5", "lfemur -30 1O 5", "'1O' is not a number", 2),
        ("lfemur -30 10 5", "lfemur -30 nan 5", "is not finite", 2),
        ("head 20", "neck 20", "unknown bone 'neck'", 2),
        ("ltibia 45", "head 45", "given twice", 2),
    ],
)
def test_bad_lines_name_line_and_frame(old, new, fragment, frame):
    err = _amc_error(AMC_TEXT.replace(old, new))
    assert fragment in err.message and err.frame == frame
    line = AMC_TEXT.replace("\r\n", "\n").split("\n").index(old) + 1
    assert err.line == line


def test_one_frame_parses():
    one = AMC_TEXT.split("\n2\n")[0] + "\n"
    motion = read_amc(one.encode("latin-1"), read_asf(TINY_ASF))
    assert motion.n_frames == 1
    np.testing.assert_allclose(
        motion.positions[0], read_amc(TINY_AMC, read_asf(TINY_ASF)).positions[0]
    )


def test_no_frames_is_an_error():
    err = _amc_error(":FULLY-SPECIFIED\n:DEGREES\n")
    assert "no frames" in err.message


def test_bone_line_before_first_frame_is_an_error():
    assert "before bone line" in _amc_error(":DEGREES\nroot 0 0 0 0 0 0\n1\n").message


def _asf_error(text: str) -> ASFParseError:
    with pytest.raises(ASFParseError) as info:
        read_asf(text.encode("latin-1"), path="bad.asf")
    assert info.value.path == "bad.asf" and info.value.line is not None
    return info.value


@pytest.mark.parametrize(
    ("old", "new", "fragment"),
    [
        ("length 0.45", "length zero", "expected a number"),
        ("length 0.45", "length -1", "positive"),
        ("angle deg", "angle grad", "'deg' or 'rad'"),
        ("dof rx\n", "dof rx rw\n", "distinct channels"),
        ("axis 0 0 20  XYZ", "axis 0 0 20  XYY", "order such as XYZ"),
        ("lfemur ltibia", "lfemur tibia", "unknown bone 'tibia'"),
        ("lowerback head", "lowerback ltibia", "two parents"),
        ("order TX TY TZ RX RY RZ", "order TX TY TZ RX RY RW", "distinct channels"),
        ("     length 4.5\n", "", "has no length"),
        ("direction 0 1 0\n     length 4.5", "direction 0 1\n     length 4.5", "3 numbers"),
    ],
)
def test_asf_errors_name_the_line(old, new, fragment):
    assert old in ASF_TEXT
    assert fragment in _asf_error(ASF_TEXT.replace(old, new, 1)).message


def test_asf_without_hierarchy_is_an_error():
    assert "no :hierarchy" in _asf_error(ASF_TEXT.split(":hierarchy")[0]).message


def test_asf_bone_not_connected_is_an_error():
    text = ASF_TEXT.replace("    lowerback head\n", "")
    assert "not connected" in _asf_error(text).message


# --------------------------------------------------------------------------------- real data


@pytest.mark.realdata
def test_hdm05_limb_lengths_are_constant(hdm05_squat):
    amc, asf = hdm05_squat
    motion = read_amc(amc.read_bytes(), read_asf(asf.read_bytes(), path=str(asf)), path=str(amc))
    names = motion.joint_names
    for a, b in [("lhumerus", "lradius"), ("lradius", "lwrist"), ("lfemur", "ltibia"),
                 ("ltibia", "lfoot"), ("rhumerus", "rradius"), ("rradius", "rwrist"),
                 ("rfemur", "rtibia"), ("rtibia", "rfoot")]:  # fmt: skip
        seg = motion.positions[:, names.index(a)] - motion.positions[:, names.index(b)]
        length = np.linalg.norm(seg, axis=1)
        assert np.ptp(length) <= 1e-6 * length.mean(), (a, b)


@pytest.mark.realdata
def test_hdm05_matches_independent_fk(hdm05_squat):
    amc, asf = hdm05_squat
    motion = read_amc(amc.read_bytes(), read_asf(asf.read_bytes()))
    amc_text = amc.read_bytes().decode("latin-1").replace("\r\n", "\n")
    # The reference is frame by frame: keep its run short.
    short = amc_text[: amc_text.find("\n11\n") + 1]
    ref = reference_amc(asf.read_bytes().decode("latin-1"), short)
    n = len(ref["root"])
    assert n == 10
    for k, name in enumerate(motion.joint_names):
        np.testing.assert_allclose(motion.positions[:n, k], ref[name], atol=1e-9, err_msg=name)


@pytest.mark.parametrize("length_unit", [0.45, 1.0])
def test_written_asf_amc_reads_back_to_the_bone_starts(length_unit):
    rng = np.random.default_rng(5)
    n = 4
    v_hip, v_femur, v_tibia = (
        np.array([0.1, -0.05, 0.0]),
        np.array([0, -0.4, 0.02]),
        np.array([0, -0.4, 0]),
    )
    bones = {"hip": ("root", v_hip), "femur": ("hip", v_femur), "tibia": ("femur", v_tibia)}
    root_rot = Rotation.random(n, random_state=1).as_matrix()
    femur_rot = Rotation.random(n, random_state=2).as_matrix()
    root = rng.uniform(-1.0, 1.0, size=(n, 3))
    asf_text, amc_text = write_asf_amc(
        bones,
        root,
        root_rot,
        {"femur": femur_rot, "tibia": Rotation.random(n, random_state=3).as_matrix()},
        axes_rad={"femur": rng.uniform(-np.pi, np.pi, size=3)},
        length_unit=length_unit,
        name="chain",
    )
    motion = read_amc(amc_text, read_asf(asf_text), fps=60.0)
    assert motion.joint_names == ("root", "hip", "femur", "tibia")
    knee = root + root_rot @ v_hip + root_rot @ femur_rot @ v_femur
    expected = np.stack([root, root, root + root_rot @ v_hip, knee], axis=1)
    np.testing.assert_allclose(motion.positions, expected, atol=1e-6)


def test_write_asf_amc_refuses_a_bad_length_unit_and_a_zero_bone():
    args = (np.zeros((1, 3)), np.eye(3)[None], {})
    with pytest.raises(ValueError, match="length_unit=0"):
        write_asf_amc({"a": ("root", np.ones(3))}, *args, length_unit=0)
    with pytest.raises(ValueError, match="bone 'a' has zero length"):
        write_asf_amc({"a": ("root", np.zeros(3))}, *args)
