from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kinemetric.errors import C3DParseError
from kinemetric.io.c3d import marker_set_mapping, read_c3d
from kinemetric.io.markersets import MARKER_SETS, normalize_label

from .synth_files import (
    CANONICAL_STANDING,
    HDM05_PELVIS,
    STANDING_PIG,
    moving,
    write_c3d,
)

CANONICAL = tuple(CANONICAL_STANDING)

# Hand-computed Harrington hip centres for the level pelvis of STANDING_PIG at frame 0:
# PW = 0.24, PD = 0.18, origin (0, 1.0, 0.08), anterior +z, superior +y, right -x.
LHIP = (0.33 * 0.24 + 0.0073, 1.0 - 0.30 * 0.24 - 0.0109, 0.08 - 0.24 * 0.18 - 0.0099)


def _index(name: str) -> int:
    return CANONICAL.index(name)


def test_plug_in_gait_joint_centres_follow_the_documented_rules():
    tr = moving(STANDING_PIG, 12)
    motion = read_c3d(write_c3d(tr), path="trial.c3d")
    assert motion.joint_names == CANONICAL
    assert motion.parents == (-1, 0, 1, 1, 3, 4, 1, 6, 7, 0, 9, 10, 0, 12, 13)
    assert motion.format == "c3d" and motion.name == "trial.c3d"
    assert motion.fps == 100.0 and motion.source_units == "mm" and motion.up_axis == "z"
    p0 = motion.positions[0]
    tol = {"atol": 1e-6}  # float32 storage of millimetres
    np.testing.assert_allclose(p0[_index("lhip")], LHIP, **tol)
    np.testing.assert_allclose(p0[_index("rhip")], (-LHIP[0], *LHIP[1:]), **tol)
    np.testing.assert_allclose(p0[_index("root")], (0.0, *LHIP[1:]), **tol)
    mid = {k: np.mean([STANDING_PIG[a] for a in v], axis=0) for k, v in {
        "lwri": ("LWRA", "LWRB"), "rwri": ("RWRA", "RWRB"), "neck": ("C7", "CLAV"),
        "head": ("LFHD", "RFHD", "LBHD", "RBHD"),
    }.items()}  # fmt: skip
    for joint, expected in mid.items():
        np.testing.assert_allclose(p0[_index(joint)], expected, **tol)
    # Lateral markers move 57 mm (knee) and 42 mm (ankle, elbow) towards the midline.
    np.testing.assert_allclose(p0[_index("lknee")], np.add(STANDING_PIG["LKNE"], (-0.057, 0, 0)))
    np.testing.assert_allclose(p0[_index("rank")], np.add(STANDING_PIG["RANK"], (0.042, 0, 0)))
    # The elbow is 42 mm from LELB on the flexion axis, normal to the upper arm and forearm.
    for side, joint in (("L", "lelb"), ("R", "relb")):
        elbow, marker = p0[_index(joint)], np.asarray(STANDING_PIG[f"{side}ELB"])
        upper = elbow - p0[_index(f"{side.lower()}sho")]
        fore = p0[_index(f"{side.lower()}wri")] - elbow
        axis = marker - elbow
        assert np.linalg.norm(axis) == pytest.approx(0.042, abs=1e-6)
        assert abs(axis @ upper) < 1e-6 and abs(axis @ fore) < 1e-6
        lateral_sign = 1.0 if side == "L" else -1.0
        assert lateral_sign * axis[0] > 0.03  # the marker is lateral of the centre
    # The shoulder sits 50 mm below the acromion marker, along the neck -> root axis.
    trunk = p0[_index("root")] - p0[_index("neck")]
    expected_lsho = np.add(STANDING_PIG["LSHO"], 0.05 * trunk / np.linalg.norm(trunk))
    np.testing.assert_allclose(p0[_index("lsho")], expected_lsho, **tol)
    # The whole body moves forward at 1.2 m/s.
    np.testing.assert_allclose(motion.positions[11] - p0, [[0, 0, 1.2 * 0.11]] * 15, atol=1e-5)
    assert marker_set_mapping(motion)["lhip"].startswith("Harrington")


def test_optional_marker_with_a_long_gap_is_ignored():
    standing = dict(STANDING_PIG, LKNM=(0.05, 0.52, 0.0))
    n = 30
    missing = {"LKNM": np.arange(n) < 20}
    motion = read_c3d(write_c3d(moving(standing, n), missing=missing))
    plain = read_c3d(write_c3d(moving(STANDING_PIG, n)))
    np.testing.assert_allclose(motion.positions, plain.positions, atol=1e-6)
    assert any(d.startswith("optional marker 'LKNM' ignored") for d in motion.diagnostics)


def test_medial_markers_give_midpoints():
    standing = dict(STANDING_PIG, LKNM=(0.05, 0.52, 0.0), RMED=(-0.06, 0.08, -0.02))
    motion = read_c3d(write_c3d(moving(standing, 3)))
    p0 = motion.positions[0]
    np.testing.assert_allclose(p0[_index("lknee")], (0.10, 0.52, 0.0), atol=1e-6)
    np.testing.assert_allclose(p0[_index("rank")], (-0.10, 0.08, -0.02), atol=1e-6)


def test_sacrum_variant_and_hdm05_waist_markers_give_the_same_hips():
    pig = read_c3d(write_c3d(moving(STANDING_PIG, 3))).positions
    sacr = dict(STANDING_PIG, SACR=(0.0, 1.0, -0.10))
    del sacr["LPSI"], sacr["RPSI"]
    hdm = {HDM05_PELVIS.get(k, k): v for k, v in STANDING_PIG.items()}
    for variant, set_name in ((sacr, "plug-in-gait-sacr"), (hdm, "hdm05-cmu")):
        motion = read_c3d(write_c3d(moving(variant, 3)))
        assert f"marker set {set_name!r}" in motion.diagnostics
        np.testing.assert_allclose(motion.positions, pig, atol=1e-6)


def test_canonical_labels_with_subject_prefix_and_aliases():
    aliases = {"root": "Pelvis", "lsho": "LeftShoulder", "rknee": "r_knee", "head": "HEAD"}
    tr = moving(CANONICAL_STANDING, 4)
    labelled = {f"Actor:{aliases.get(k, k)}": v for k, v in tr.items()}
    motion = read_c3d(write_c3d(labelled))
    expected = np.stack([tr[j] for j in CANONICAL], axis=1)
    np.testing.assert_allclose(motion.positions, expected, atol=1e-6)


def test_canonical_set_is_tried_before_marker_sets():
    # A file with both joint centres and Plug-in Gait markers uses the centres.
    both = {**moving(STANDING_PIG, 2), **moving(CANONICAL_STANDING, 2)}
    motion = read_c3d(write_c3d(both))
    assert "marker set 'canonical'" in motion.diagnostics


@pytest.mark.parametrize("units", ["mm", "cm", "m"])
def test_units_are_converted_to_metres(units):
    tr = moving(CANONICAL_STANDING, 2)
    motion = read_c3d(write_c3d(tr, units=units))
    np.testing.assert_allclose(motion.positions[0, 0], CANONICAL_STANDING["root"], atol=1e-6)
    assert motion.source_units == units


def test_unknown_unit_is_an_error():
    with pytest.raises(C3DParseError, match="POINT:UNITS 'furl'"):
        read_c3d(write_c3d(moving(CANONICAL_STANDING, 2), units="furl"))


def test_y_up_file_is_left_as_is_and_integer_storage_reads():
    tr = moving(CANONICAL_STANDING, 3)
    motion = read_c3d(write_c3d(tr, z_up=False, point_scale=0.1))
    assert motion.up_axis == "y"
    assert any("+Y" in d for d in motion.diagnostics)
    expected = np.stack([tr[j] for j in CANONICAL], axis=1)
    np.testing.assert_allclose(motion.positions, expected, atol=1e-4)  # 0.1 mm steps


def test_analog_channels_do_not_shift_points():
    tr = moving(CANONICAL_STANDING, 3)
    motion = read_c3d(write_c3d(tr, n_analog=3))
    np.testing.assert_allclose(motion.positions[:, 0], tr["root"], atol=1e-6)


def test_short_gaps_are_filled_linearly_and_held_at_the_ends():
    n = 30
    tr = moving(STANDING_PIG, n)
    gaps = {
        "LWRA": np.isin(np.arange(n), range(10, 20)),  # interior, exactly max_gap_frames
        "C7": np.arange(n) < 3,  # leading
        "RKNE": np.arange(n) >= n - 2,  # trailing
    }
    motion = read_c3d(write_c3d(tr, missing=gaps), max_gap_frames=10)
    full = read_c3d(write_c3d(tr))
    wri = _index("lwri")
    np.testing.assert_allclose(motion.positions[:, wri], full.positions[:, wri], atol=1e-5)
    # C7 is held at its frame-3 value, so the neck (mid C7-CLAV) moves at half speed there.
    neck = motion.positions[:, _index("neck")]
    np.testing.assert_allclose(neck[0] - neck[3], [0, 0, -0.5 * 1.2 * 0.03], atol=1e-5)
    assert "filled 1 gap(s) of 'C7' (3 frames): 0-2 (leading)" in motion.diagnostics
    assert "filled 1 gap(s) of 'RKNE' (2 frames): 28-29 (trailing)" in motion.diagnostics
    assert "filled 1 gap(s) of 'LWRA' (10 frames): 10-19" in motion.diagnostics


def test_nan_and_all_zero_samples_are_gaps():
    tr = moving(STANDING_PIG, 8)
    tr["LWRB"] = tr["LWRB"].copy()
    tr["LWRB"][2] = np.nan
    tr["LWRB"][5] = 0.0
    motion = read_c3d(write_c3d(tr))
    full = read_c3d(write_c3d(moving(STANDING_PIG, 8)))
    np.testing.assert_allclose(motion.positions, full.positions, atol=1e-5)
    assert "filled 2 gap(s) of 'LWRB' (2 frames): 2-2, 5-5" in motion.diagnostics


@pytest.mark.parametrize(
    ("frames", "where"), [(range(5, 17), "5-16"), (range(0, 11), "0-10"), (range(19, 30), "19-29")]
)
def test_long_gap_names_marker_and_frames(frames, where):
    n = 30
    missing = {"LANK": np.isin(np.arange(n), frames)}
    with pytest.raises(C3DParseError, match=rf"'LANK' is missing in frames {where}") as info:
        read_c3d(write_c3d(moving(STANDING_PIG, n), missing=missing), path="gap.c3d")
    assert info.value.frame == frames[0]
    assert info.value.path == "gap.c3d"


def test_marker_never_visible_is_an_error():
    n = 4
    missing = {"RFHD": np.ones(n, dtype=bool)}
    with pytest.raises(C3DParseError, match="'RFHD' is never visible"):
        read_c3d(write_c3d(moving(STANDING_PIG, n), missing=missing), max_gap_frames=100)


def test_missing_markers_name_the_closest_set():
    partial = {k: v for k, v in STANDING_PIG.items() if k not in ("LWRB", "RBHD")}
    with pytest.raises(C3DParseError, match="'plug-in-gait', which lacks RBHD, LWRB") as info:
        read_c3d(write_c3d(moving(partial, 2)), path="partial.c3d")
    assert "LWRA" in str(info.value)  # the labels found are listed


def test_labels_normalise_case_and_prefix():
    assert normalize_label("Subject 1:l_asi ") == "LASI"
    assert normalize_label("rfhd") == "RFHD"
    lower = {f"s1:{k.lower()}": v for k, v in moving(STANDING_PIG, 2).items()}
    motion = read_c3d(write_c3d(lower))
    assert "marker set 'plug-in-gait'" in motion.diagnostics


def test_every_marker_set_documents_a_group_for_every_joint():
    for marker_set in MARKER_SETS:
        assert set(marker_set.groups) == set(CANONICAL), marker_set.name


GOOD = write_c3d(moving(CANONICAL_STANDING, 3), n_analog=1)


def test_header_claiming_a_billion_frames_is_refused_without_allocating():
    # TRIAL:ACTUAL_END_FIELD decides the last frame; rewrite it through the parameter bytes.
    data = bytearray(GOOD)
    key = b"ACTUAL_END_FIELD"
    at = data.find(key)
    assert at > 0
    # name, then int16 offset, int8 type, int8 ndim, dims…, then the two uint16 words.
    start = at + len(key) + 2 + 1 + 1 + 1
    struct.pack_into("<HH", data, start, 10**9 % 65536, 10**9 // 65536)
    with pytest.raises(C3DParseError, match="header claims"):
        read_c3d(bytes(data), path="huge.c3d")


def test_non_c3d_and_short_bytes_raise():
    with pytest.raises(C3DParseError, match="shorter than a C3D header"):
        read_c3d(b"\x02P" + b"\0" * 100)
    with pytest.raises(C3DParseError):
        read_c3d(b"HIERARCHY\n" * 100)


def test_zero_rate_is_a_parse_error():
    data = bytearray(write_c3d(moving(CANONICAL_STANDING, 2)))
    at = data.find(b"\x04\x02RATE")  # the POINT group (id 2) parameter named RATE
    assert at >= 0
    struct.pack_into("<f", data, at + 2 + 4 + 2 + 1 + 1, 0.0)  # name, offset, type, ndim
    struct.pack_into("<f", data, 20, 0.0)  # the header's copy of the rate
    with pytest.raises(C3DParseError):  # py-c3d or our own check refuses it, never a crash
        read_c3d(bytes(data))


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    cut=st.integers(0, len(GOOD)),
    flips=st.lists(st.tuples(st.integers(0, len(GOOD) - 1), st.integers(0, 255)), max_size=6),
)
def test_truncated_or_mutated_files_parse_or_raise_parse_error(cut, flips):
    data = bytearray(GOOD[:cut])
    for pos, value in flips:
        if pos < len(data):
            data[pos] = value
    try:
        motion = read_c3d(bytes(data), path="fuzz.c3d")
    except C3DParseError as err:
        assert err.path == "fuzz.c3d"
    else:
        assert motion.positions.shape[1:] == (15, 3)
        assert motion.n_frames * 100 <= len(data)


def test_load_motion_sniffs_c3d_and_maps_to_canonical():
    from kinemetric.io import load_motion, to_canonical

    data = write_c3d(moving(STANDING_PIG, 4))
    motion = load_motion(data)
    assert motion.format == "c3d"
    canonical = to_canonical(motion)
    np.testing.assert_array_equal(canonical.positions, read_c3d(data).positions)


@pytest.mark.parametrize(
    ("kind", "marker_set"),
    [("walk", "plug-in-gait"), ("turn", "plug-in-gait-sacr"), ("run", "hdm05-cmu"),
     ("wave", "plug-in-gait"), ("kick", "plug-in-gait"), ("raise_hand", "hdm05-cmu"),
     ("bow", "plug-in-gait")],
)  # fmt: skip
def test_markers_on_a_moving_synthetic_body_give_its_joint_centres(kind, marker_set):
    from kinemetric.synth import generate

    body = generate(kind, seed=3, n_frames=45, noise=0.02)
    motion = read_c3d(body.to_c3d(marker_set=marker_set, subject="Actor01"))
    assert f"marker set {marker_set!r}" in motion.diagnostics
    assert motion.fps == body.fps
    truth = body.canonical_positions()
    hips = truth[:, [_index("lhip"), _index("rhip")]]
    truth[:, 0] = hips.mean(axis=1)  # the C3D root is the midpoint of the hip centres
    exact = [_index(n) for n in ("root", "lhip", "rhip", "neck", "head", "lwri", "rwri")]
    np.testing.assert_allclose(motion.positions[:, exact], truth[:, exact], atol=1e-4)
    error = np.linalg.norm(motion.positions - truth, axis=-1)  # (n_frames, 15)
    assert error.max() < 0.03  # offset rules for knees, ankles, elbows (hinge) and shoulders


def test_canonical_points_of_a_synthetic_body_read_back_exactly():
    from kinemetric.synth import generate

    body = generate("punch", seed=1, n_frames=20)
    for units, up_axis in (("m", "y"), ("cm", "z")):
        motion = read_c3d(body.to_c3d(marker_set="canonical", units=units, up_axis=up_axis))
        np.testing.assert_allclose(motion.positions, body.canonical_positions(), atol=1e-5)


def test_writer_refuses_what_it_cannot_store():
    from kinemetric.io.c3d import write_c3d

    tr = moving(CANONICAL_STANDING, 2)
    with pytest.raises(ValueError, match="int16"):
        write_c3d(tr, fps=100, point_scale=0.01)  # 1.65 m = 165000 steps of 0.01 mm
    with pytest.raises(ValueError, match="units"):
        write_c3d(tr, fps=100, units="inch")
    with pytest.raises(ValueError, match="empty"):
        write_c3d({}, fps=100)
