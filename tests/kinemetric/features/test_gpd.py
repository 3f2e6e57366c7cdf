"""GPD (METHOD.md sec 2 and sec 13 items 1-2)."""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from kinemetric.features.gpd import (
    BLOCK_OFFSETS,
    BLOCK_ORDER,
    LINES,
    N_GPD_FEATURES,
    PLANES,
    _angle,  # the fast arctangent, pinned to np.arctan2
    block_slice,
    compute_gpd,
    estimate_body_size,
    feature_names,
    lines_in_plane,
)

from .helpers import random_poses, rotation

BODY_FRAME_BLOCKS = ("J_c", "JJ_o")
LENGTH_BLOCKS = ("J_c", "JJ_d", "JL_d", "JP_d")
NAMES = feature_names()
INDEX = {name: i for i, name in enumerate(NAMES)}


def block(g: np.ndarray, name: str) -> np.ndarray:
    return g[..., block_slice(name)]


# --- an independent, frame-by-frame reference written from METHOD.md sec 2 -------------------


def _unit(v):
    n = np.linalg.norm(v)
    return v / n if n >= 1e-9 else np.zeros(3)


def _ang(u, v):
    return float(np.arctan2(np.linalg.norm(np.cross(u, v)), np.dot(u, v)))


def reference_gpd(p: np.ndarray) -> np.ndarray:
    """Slow GPD straight from the spec: one frame at a time, plain loops."""
    n_frames = p.shape[0]
    normals = np.zeros((n_frames, len(PLANES), 3))
    valid = np.zeros((n_frames, len(PLANES)), dtype=bool)
    for t in range(n_frames):
        for k, (a, b, c) in enumerate(PLANES):
            e1, e2 = p[t, b] - p[t, a], p[t, c] - p[t, a]
            cr = np.cross(e1, e2)
            ok = np.linalg.norm(cr) >= 0.05 * np.linalg.norm(e1) * np.linalg.norm(e2)
            valid[t, k] = ok and min(np.linalg.norm(e1), np.linalg.norm(e2)) >= 1e-9
            normals[t, k] = _unit(cr)
    for k in range(len(PLANES)):  # last valid, leading frames take the first valid, none -> 0
        good = np.flatnonzero(valid[:, k])
        for t in range(n_frames):
            if len(good) == 0:
                normals[t, k] = 0.0
            elif not valid[t, k]:
                before = good[good < t]
                normals[t, k] = normals[before[-1] if len(before) else good[0], k]
    heading = []
    for t in range(n_frames):
        e = None
        for left, right in ((9, 12), (3, 6)):
            d = p[t, left] - p[t, right]
            h = np.hypot(d[0], d[2])
            if h >= 1e-6 * np.linalg.norm(d) and h >= 1e-9:
                e = np.array([d[0], 0.0, d[2]]) / h
                break
        heading.append(e)
    usable = [e for e in heading if e is not None]
    last = usable[0] if usable else np.array([1.0, 0.0, 0.0])
    rows = []
    for t in range(n_frames):
        h = heading[t]
        last = h if h is not None else last
        ex, ey = last, np.array([0.0, 1.0, 0.0])
        R = np.stack([ex, ey, np.cross(ex, ey)])
        o = np.array([p[t, 0, 0], 0.0, p[t, 0, 2]])
        P, n = p[t], normals[t]
        f = [R @ (P[j] - o) for j in range(15)]
        pairs = list(combinations(range(15), 2))
        f = list(np.concatenate(f))
        f += [np.linalg.norm(P[j] - P[i]) for i, j in pairs]
        for i, j in pairs:
            f += list(R @ _unit(P[j] - P[i]))
        for a, b in LINES:
            u = _unit(P[b] - P[a])
            for j in range(15):
                if j not in (a, b):
                    w = P[j] - P[a]
                    f.append(np.linalg.norm(w - np.dot(w, u) * u))
        units = [_unit(P[b] - P[a]) for a, b in LINES]
        f += [_ang(units[l1], units[l2]) for l1, l2 in combinations(range(len(LINES)), 2)]
        for k, pl in enumerate(PLANES):
            f += [np.dot(P[j] - P[pl[0]], n[k]) for j in range(15) if j not in pl]
        for k, pl in enumerate(PLANES):
            inside = lines_in_plane(pl)
            f += [_ang(units[li], n[k]) for li in range(len(LINES)) if li not in inside]
        f += [_ang(n[k], n[m]) for k, m in combinations(range(len(PLANES)), 2)]
        rows.append(f)
    return np.array(rows)


# --- sec 13 item 1: count and layout ---------------------------------------------------------


def test_layout_matches_method_section_2():
    assert N_GPD_FEATURES == 1683
    assert list(BLOCK_OFFSETS) == list(BLOCK_ORDER)
    offsets = {name: off for name, (off, _) in BLOCK_OFFSETS.items()}
    assert offsets == {
        "J_c": 0,
        "JJ_d": 45,
        "JJ_o": 150,
        "JL_d": 465,
        "LL_a": 842,
        "JP_d": 1248,
        "LP_a": 1368,
        "PP_a": 1638,
    }
    counts = [count for _, count in BLOCK_OFFSETS.values()]
    assert counts == [45, 105, 315, 377, 406, 120, 270, 45]
    assert len(LINES) == 29 and len(set(LINES)) == 29
    assert len(PLANES) == 10
    assert [len(lines_in_plane(pl)) for pl in PLANES] == [3, 3, 3, 3, 2, 2, 2, 2, 0, 0]
    assert sum(len(lines_in_plane(pl)) for pl in PLANES) == 20


def test_feature_names_are_unique_and_follow_the_block_order():
    assert len(NAMES) == N_GPD_FEATURES == len(set(NAMES))
    for name, (off, count) in BLOCK_OFFSETS.items():
        assert all(n.startswith(name + "[") for n in NAMES[off : off + count])


def test_output_shape_dtype_and_layout(rng):
    g = compute_gpd(random_poses(rng, 3))
    assert g.shape == (3, 1683) and g.dtype == np.float64
    assert compute_gpd(np.zeros((0, 15, 3))).shape == (0, 1683)


@pytest.mark.parametrize("n_frames", [1, 7, 300])  # 300 crosses the internal frame blocks
def test_matches_frame_by_frame_reference(rng, n_frames):
    p = random_poses(rng, n_frames)
    if n_frames > 1:
        p[1, 5] = p[1, 4] + 0.5 * (p[1, 4] - p[1, 3])  # straight left elbow: degenerate plane 0
    want = reference_gpd(p[: min(n_frames, 12)])
    got = compute_gpd(p)[: min(n_frames, 12)]
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


def planes_valid(p: np.ndarray) -> np.ndarray:
    """(n_frames,) True where no plane is degenerate, so no normal is borrowed from elsewhere."""
    a, b, c = (p[:, [pl[i] for pl in PLANES]] for i in range(3))
    e1, e2 = b - a, c - a
    sine = np.linalg.norm(np.cross(e1, e2), axis=-1)
    return (sine >= 0.05 * np.linalg.norm(e1, axis=-1) * np.linalg.norm(e2, axis=-1)).all(axis=1)


def test_blocks_computed_in_frame_blocks_agree_with_single_frames(rng):
    p = random_poses(rng, 1300)
    p = p[planes_valid(p)][:260]
    assert len(p) == 260
    whole = compute_gpd(p)
    singles = np.vstack([compute_gpd(p[t : t + 1]) for t in (0, 127, 128, 259)])
    np.testing.assert_allclose(whole[[0, 127, 128, 259]], singles, rtol=0, atol=1e-12)


# --- sec 13 item 2: invariance ---------------------------------------------------------------


def test_horizontal_translation_and_yaw_leave_every_block_unchanged(rng):
    p = random_poses(rng, 20)
    moved = p @ rotation([0, 1, 0], 1.234).T + np.array([2.5, 0.0, -7.0])
    np.testing.assert_allclose(compute_gpd(moved), compute_gpd(p), rtol=1e-9, atol=1e-9)


def test_rotation_about_another_axis_changes_only_body_frame_blocks(rng):
    p = random_poses(rng, 20)
    g = compute_gpd(p)
    tilted = compute_gpd(p @ rotation([1, 0, 0.3], 0.7).T + np.array([0.0, 1.0, 0.0]))
    for name in BLOCK_ORDER:
        if name in BODY_FRAME_BLOCKS:
            assert np.abs(block(tilted, name) - block(g, name)).max() > 1e-2, name
        else:
            np.testing.assert_allclose(block(tilted, name), block(g, name), atol=1e-9, err_msg=name)


def test_vertical_translation_moves_only_joint_heights(rng):
    p = random_poses(rng, 5)
    g, up = compute_gpd(p), compute_gpd(p + np.array([0.0, 0.3, 0.0]))
    diff = up - g
    jc_y = np.zeros(N_GPD_FEATURES, dtype=bool)
    jc_y[1:45:3] = True
    np.testing.assert_allclose(diff[:, jc_y], 0.3, atol=1e-12)
    np.testing.assert_allclose(diff[:, ~jc_y], 0.0, atol=1e-9)


# --- hand-checked values ----------------------------------------------------------------------


def tiny_pose() -> np.ndarray:
    """A person facing +z at the origin: left arm bent up, right arm straight, left knee forward."""
    p = np.array(
        [
            [0.0, 1.0, 0.0],  # root
            [0.0, 1.5, 0.0],  # neck
            [0.0, 1.7, 0.0],  # head
            [0.2, 1.5, 0.0],  # lsho
            [0.5, 1.5, 0.0],  # lelb
            [0.5, 1.8, 0.0],  # lwri: elbow bent 90 degrees upwards
            [-0.2, 1.5, 0.0],  # rsho
            [-0.5, 1.5, 0.0],  # relb
            [-0.8, 1.5, 0.0],  # rwri: straight arm, plane 1 never valid
            [0.1, 1.0, 0.0],  # lhip
            [0.1, 0.5, 0.1],  # lknee
            [0.1, 0.0, 0.0],  # lank
            [-0.1, 1.0, 0.0],  # rhip
            [-0.1, 0.5, 0.0],  # rknee
            [-0.1, 0.0, 0.0],  # rank
        ]
    )
    return p[None]


def test_hand_checked_values_on_a_tiny_pose():
    g = compute_gpd(tiny_pose())[0]
    v = {name: g[INDEX[name]] for name in INDEX}
    # The body frame is the world frame here: e_x = +x (rhip -> lhip), origin under the root.
    assert (v["J_c[j=0,x]"], v["J_c[j=0,y]"], v["J_c[j=0,z]"]) == (0.0, 1.0, 0.0)
    assert v["J_c[j=10,z]"] == pytest.approx(0.1)
    assert v["JJ_d[0,1]"] == pytest.approx(0.5)
    assert v["JJ_d[3,5]"] == pytest.approx(np.hypot(0.3, 0.3))
    assert (v["JJ_o[0,1,x]"], v["JJ_o[0,1,y]"], v["JJ_o[0,1,z]"]) == (0.0, 1.0, 0.0)
    assert v["JJ_o[1,3,x]"] == pytest.approx(1.0)
    assert v["JL_d[l=(0,1),j=3]"] == pytest.approx(0.2)  # lsho from the spine line
    assert v["JL_d[l=(3,4),j=5]"] == pytest.approx(0.3)  # lwri from the upper-arm line
    assert v["LL_a[(1,3),(3,4)]"] == pytest.approx(0.0, abs=1e-12)  # parallel lines
    assert v["LL_a[(3,4),(4,5)]"] == pytest.approx(np.pi / 2)
    assert v["LL_a[(1,3),(1,6)]"] == pytest.approx(np.pi)  # opposite directions
    # Plane 0 (lsho, lelb, lwri) has normal (0.3,0,0) x (0.3,0.3,0) / |.| = +z.
    assert v["JP_d[p=(3,4,5),j=10]"] == pytest.approx(0.1)
    assert v["JP_d[p=(3,4,5),j=0]"] == pytest.approx(0.0)
    assert v["LP_a[p=(3,4,5),l=(0,1)]"] == pytest.approx(np.pi / 2)
    assert v["LP_a[p=(3,4,5),l=(9,10)]"] == pytest.approx(np.arctan2(0.5, 0.1))  # (0,-.5,.1)
    # Plane 1 (the straight right arm) is never valid: all its values are 0.
    plane1 = [i for i, name in enumerate(NAMES) if "(6,7,8)" in name and name[:4] != "JL_d"]
    assert len(plane1) == 12 + 26 + 9
    assert np.all(g[plane1] == 0.0)
    # Plane 8 (neck, lhip, rhip): normal (0.1,-0.5,0) x (-0.1,-0.5,0) -> -z; plane 0: +z.
    assert v["PP_a[(3,4,5),(1,9,12)]"] == pytest.approx(np.pi)


def test_length_scale_divides_exactly_the_length_blocks(rng):
    p = random_poses(rng, 4)
    g, scaled = compute_gpd(p), compute_gpd(p, length_scale_m=1.7)
    for name in BLOCK_ORDER:
        want = block(g, name) / 1.7 if name in LENGTH_BLOCKS else block(g, name)
        np.testing.assert_allclose(block(scaled, name), want, rtol=1e-12, atol=1e-15)


def test_body_size_is_the_median_of_spine_neck_and_mean_leg_length(rng):
    p = np.repeat(tiny_pose(), 3, axis=0)
    p[1, 2, 1] += 0.1  # taller head in frame 1, shorter in frame 2
    p[2, 2, 1] -= 0.1
    leg_l = np.hypot(0.5, 0.1) * 2
    want = 0.5 + 0.2 + (leg_l + 1.0) / 2
    assert estimate_body_size(p) == pytest.approx(want)
    moved = random_poses(rng, 9)
    rot = moved @ rotation([1, 2, 3], 0.9).T
    assert estimate_body_size(rot) == pytest.approx(estimate_body_size(moved))


# --- guards -----------------------------------------------------------------------------------


def test_degenerate_plane_reuses_the_last_valid_normal_and_leading_frames_the_first(rng):
    p = random_poses(rng, 6, bend=0.5)
    straight = [0, 1, 4]  # frames where the left elbow is straight: plane 0 degenerate
    for t in straight:
        p[t, 5] = p[t, 4] + 0.8 * (p[t, 4] - p[t, 3])
    g = compute_gpd(p)
    jp0 = slice(BLOCK_OFFSETS["JP_d"][0], BLOCK_OFFSETS["JP_d"][0] + 12)
    normals = []
    for t in range(6):
        e1, e2 = p[t, 4] - p[t, 3], p[t, 5] - p[t, 3]
        n = np.cross(e1, e2)
        normals.append(n / np.linalg.norm(n))
    use = {0: 2, 1: 2, 2: 2, 3: 3, 4: 3, 5: 5}  # frame -> frame whose normal it takes
    others = [j for j in range(15) if j not in PLANES[0]]
    for t, src in use.items():
        want = (p[t, others] - p[t, 3]) @ normals[src]
        np.testing.assert_allclose(g[t, jp0], want, atol=1e-12)


def test_a_clip_collapsed_to_one_point_gives_all_zeros():
    g = compute_gpd(np.full((2, 15, 3), 0.5))
    assert np.all(g[:, 1:45:3] == 0.5)  # joint heights
    g[:, 1:45:3] = 0.0
    assert np.all(g == 0.0)  # every other length, direction and angle is guarded to 0


def test_collinear_and_coincident_joints_give_finite_zero_guarded_values():
    p = np.zeros((2, 15, 3))
    p[0, :, 1] = np.linspace(0, 1.4, 15)  # every joint on one vertical line
    p[1] = tiny_pose()[0]
    p[1, 4] = p[1, 3]  # zero-length upper arm
    g = compute_gpd(p)
    assert np.isfinite(g).all()
    line_angles = [INDEX[n] for n in NAMES if n.startswith("LL_a") and "(3,4)" in n]
    assert len(line_angles) == 28
    assert np.all(g[1, line_angles] == 0.0)
    assert g[1, INDEX["JJ_o[3,4,x]"]] == 0.0
    # Frame 0 has no valid plane; the planes valid in frame 1 lend it their normals.
    pp = g[:, block_slice("PP_a")]
    np.testing.assert_array_equal(pp[0], pp[1])
    # Plane 0 (lsho, lelb, lwri) is degenerate in both frames (lelb == lsho in frame 1).
    jp0 = [INDEX[n] for n in NAMES if n.startswith("JP_d[p=(3,4,5)")]
    assert np.all(g[:, jp0] == 0.0)


def test_heading_falls_back_to_shoulders_then_previous_frame():
    base = tiny_pose()[0] @ rotation([0, 1, 0], 0.6).T
    p = np.repeat(base[None], 3, axis=0)
    p[1, 12] = p[1, 9] + [0.0, -0.2, 0.0]  # hips stacked vertically: use the shoulders
    p[2, 12] = p[2, 9] + [0.0, -0.2, 0.0]
    p[2, 6] = p[2, 3] + [0.0, 0.3, 0.0]  # shoulders vertical too: keep frame 1's heading
    g = compute_gpd(p)
    jc = block(g, "J_c").reshape(3, 15, 3)
    np.testing.assert_allclose(jc[1, 3], jc[0, 3], atol=1e-12)  # same heading as frame 0
    np.testing.assert_allclose(jc[2, 1], jc[0, 1], atol=1e-12)
    assert jc[0, 9, 0] > 0  # lhip is on +x of the body frame


def test_rejects_bad_shapes_non_finite_values_and_bad_scale():
    with pytest.raises(ValueError, match="shape"):
        compute_gpd(np.zeros((4, 14, 3)))
    p = np.zeros((2, 15, 3))
    p[1, 3, 0] = np.nan
    with pytest.raises(ValueError, match="frame 1"):
        compute_gpd(p)
    with pytest.raises(ValueError, match="length_scale_m"):
        compute_gpd(np.zeros((2, 15, 3)), length_scale_m=0.0)
    with pytest.raises(ValueError, match="block"):
        block_slice("XX")


def test_angles_are_arctan2_of_the_cross_norm_and_dot_within_one_ulp(rng):
    # _angle evaluates atan(|u x v| / u.v) plus pi for obtuse pairs; np.arctan2 is the definition.
    u = rng.normal(size=(3, 4000)) * rng.choice([1e-6, 1.0, 1e6], size=4000)
    v = rng.normal(size=(3, 4000))
    v[:, :500] = u[:, :500] * rng.uniform(-2, 2, size=500)  # parallel and antiparallel
    v[:, 500:1000] = np.cross(u[:, 500:1000].T, rng.normal(size=(500, 3))).T  # orthogonal
    u[:, 1000:1100] = 0.0  # a zero vector: angle 0
    u[:, 1100:1200] = -0.0
    v[:, 1100:1200] = -np.abs(v[:, 1100:1200])  # -0.0 against negative components: still 0
    u[:, 1200:1300] = rng.choice([-1.0, 1.0], size=(3, 100))  # exactly opposite: pi
    v[:, 1200:1300] = -u[:, 1200:1300]
    got = np.empty(4000)
    _angle(u, v, got)
    want = np.arctan2(np.linalg.norm(np.cross(u.T, v.T), axis=1), np.einsum("ij,ij->j", u, v))
    want[1000:1200] = 0.0
    assert np.all(np.abs(got - want) <= np.spacing(want) + 1e-300)
    assert np.all(got[1000:1200] == 0.0) and np.all(got[1200:1300] == np.pi)
    assert np.all((got >= 0.0) & (got <= np.pi))


# --- hostile geometry -------------------------------------------------------------------------

ANGLES = ("LL_a", "LP_a", "PP_a")
DISTANCES = ("JJ_d", "JL_d")


@settings(max_examples=60, deadline=None)
@given(
    arrays(
        np.float64,
        (3, 15, 3),
        # few distinct values: coincident joints, collinear limbs, vertical hips, flat planes
        elements=st.sampled_from([0.0, 1.0, -1.0, 1e-12, 0.5, 1e3]),
    )
)
def test_any_finite_pose_gives_finite_values_in_range(p):
    g = compute_gpd(p)
    assert np.isfinite(g).all()
    for name in ANGLES:
        a = block(g, name)
        assert np.all((a >= 0.0) & (a <= np.pi))
    for name in DISTANCES:
        assert np.all(block(g, name) >= 0.0)
    jj_o = block(g, "JJ_o").reshape(len(p), 105, 3)
    norms = np.linalg.norm(jj_o, axis=-1)
    assert np.all((np.abs(norms - 1.0) < 1e-12) | (norms == 0.0))
