from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kinemetric.io import load_motion, to_canonical
from kinemetric.io.joints import read_joint_array
from kinemetric.synth import (
    JOINT_NAMES,
    JOINT_PARENTS,
    MOTION_KINDS,
    generate,
    generate_dataset,
    make_skeleton,
)

J = {n: i for i, n in enumerate(JOINT_NAMES)}


def _segment_lengths(motion) -> np.ndarray:
    pos = motion.positions
    bones = [(j, p) for j, p in enumerate(JOINT_PARENTS) if p >= 0]
    return np.stack([np.linalg.norm(pos[:, j] - pos[:, p], axis=-1) for j, p in bones], axis=1)


@pytest.mark.parametrize("kind", MOTION_KINDS)
def test_every_kind_has_shapes_constant_bones_and_feet_on_the_ground(kind):
    motion = generate(kind, seed=11, noise=0.03, style=0.5)
    assert motion.positions.shape == (motion.n_frames, len(JOINT_NAMES), 3)
    assert motion.n_frames >= 90  # 3-4 s at 30 fps
    assert np.isfinite(motion.positions).all()
    lengths = _segment_lengths(motion)
    np.testing.assert_allclose(lengths, np.broadcast_to(lengths[0], lengths.shape), atol=1e-9)
    ends = motion.end_site_positions()
    lowest = np.minimum(motion.positions[..., 1].min(axis=1), ends[..., 1].min(axis=1))
    assert lowest.min() > -0.02  # nothing sinks into the floor (the heel is the contact)
    if kind != "jump":
        assert np.median(lowest) < 0.03
    # The motion really moves.
    assert np.ptp(motion.canonical_positions() - motion.positions[:, :1], axis=0).max() > 0.1


def test_generation_is_deterministic_per_seed():
    a = generate("wave", seed=4, noise=0.02)
    b = generate("wave", seed=4, noise=0.02)
    c = generate("wave", seed=5, noise=0.02)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.params == b.params
    assert not np.allclose(a.positions, c.positions)
    lib1 = generate_dataset(2, ("walk", "bow"), seed=3, n_frames=20)
    lib2 = generate_dataset(2, ("walk", "bow"), seed=3, n_frames=20)
    for m1, m2 in zip(lib1, lib2, strict=True):
        np.testing.assert_array_equal(m1.positions, m2.positions)


def test_rest_skeleton_has_the_requested_height_and_feet_at_zero():
    for height in (1.5, 1.75, 1.95):
        skel = make_skeleton(height, {"legs": 1.05, "arms": 0.95})
        spine_chain = [J[n] for n in ("Hips", "Spine", "Spine1", "Neck", "Neck1", "Head")]
        top = skel.offsets[spine_chain, 1].sum() + skel.end_site("Head")[1]
        assert top == pytest.approx(height)
        leg_chain = [J[n] for n in ("Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase")]
        assert skel.offsets[leg_chain, 1].sum() == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_array_equal(skel.offsets[J["LeftShoulder"]], skel.offsets[J["Neck"]])


@pytest.mark.parametrize("kind", ["walk", "jump", "kick", "wave", "turn"])
@pytest.mark.parametrize("units", ["cm", "m"])
def test_bvh_export_reads_back_to_the_same_canonical_positions(kind, units):
    motion = generate(kind, seed=2, noise=0.04, n_frames=40)
    text = motion.to_bvh(units=units, channel_order="random", seed=7)
    read = load_motion(text.encode(), format="bvh")
    assert read.joint_names == JOINT_NAMES
    assert read.source_units == units
    canonical = to_canonical(read)
    np.testing.assert_allclose(canonical.positions, motion.canonical_positions(), atol=1e-6)
    np.testing.assert_allclose(read.positions, motion.positions, atol=1e-6)


def test_bvh_channel_orders_are_written_per_joint():
    motion = generate("punch", seed=1, n_frames=3)
    text = motion.to_bvh(channel_order={"Hips": "YXZ", "LeftArm": "XZY"})
    assert "CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation" in text
    assert "CHANNELS 3 Xrotation Zrotation Yrotation" in text
    assert text.count("End Site") == 5
    with pytest.raises(ValueError, match="channel order"):
        motion.to_bvh(channel_order="XXY")


@pytest.mark.parametrize("kind", ["run", "squat", "punch", "bow", "raise_hand"])
@pytest.mark.parametrize("random_axes", [False, True])
def test_asf_amc_export_reads_back_to_the_same_canonical_positions(kind, random_axes):
    motion = generate(kind, seed=9, noise=0.04, n_frames=40)
    asf, amc = motion.to_asf_amc(random_axes=random_axes, seed=3)
    assert ":units" in asf and "angle deg" in asf and "length 0.45" in asf
    for bone in ("lhipjoint", "lfemur", "ltibia", "lfoot", "ltoes", "lowerback", "upperback",
                 "thorax", "lowerneck", "upperneck", "head", "lclavicle", "lhumerus", "lradius",
                 "lwrist", "lhand", "rhand"):  # fmt: skip
        assert f"name {bone}\n" in asf
    read = load_motion(amc.encode(), skeleton=asf.encode(), fps=motion.fps)
    canonical = to_canonical(read)
    np.testing.assert_allclose(canonical.positions, motion.canonical_positions(), atol=1e-6)


def test_asf_length_unit_is_honoured():
    motion = generate("walk", seed=1, n_frames=5)
    asf, amc = motion.to_asf_amc(length_unit=1.0)
    read = load_motion(amc.encode(), skeleton=asf.encode(), fps=30)
    np.testing.assert_allclose(
        to_canonical(read).positions, motion.canonical_positions(), atol=1e-6
    )


@pytest.mark.parametrize("encoding", ["npz", "json"])
def test_joint_array_export_is_the_ground_truth(encoding):
    motion = generate("squat", seed=6, n_frames=12)
    read = read_joint_array(motion.to_joint_array(encoding))
    np.testing.assert_array_equal(read.positions, motion.positions)
    assert read.joint_names == JOINT_NAMES and read.parents == JOINT_PARENTS
    np.testing.assert_allclose(
        to_canonical(motion.to_motion()).positions, motion.canonical_positions()
    )


@pytest.mark.parametrize("side", ["Left", "Right"])
def test_side_chooses_the_active_hand(side):
    motion = generate("raise_hand", seed=0, side=side)
    hand = motion.positions[:, J[f"{side}Hand"], 1]
    other = motion.positions[:, J[("Right" if side == "Left" else "Left") + "Hand"], 1]
    head = motion.positions[:, J["Head"], 1]
    assert (hand > head).any()
    assert not (other > head).any()


def test_speed_and_style_change_tempo_and_amplitude():
    slow = generate("walk", seed=3, speed=0.8, n_frames=60)
    fast = generate("walk", seed=3, speed=1.6, n_frames=60)
    travel = [np.linalg.norm(m.root_position[-1, [0, 2]] - m.root_position[0, [0, 2]])
              for m in (slow, fast)]  # fmt: skip
    assert travel[1] == pytest.approx(2 * travel[0], rel=1e-9)
    small = generate("squat", seed=3, style=-1.0)
    large = generate("squat", seed=3, style=1.0)
    depth = [np.ptp(m.positions[:, J["Hips"], 1]) for m in (small, large)]
    assert depth[1] > 1.3 * depth[0]


def test_dataset_is_labelled_varied_and_separable_by_vgpd():
    from kinemetric.features.gpd import compute_gpd

    library = generate_dataset(4, seed=0)
    assert len(library) == 4 * len(MOTION_KINDS)
    labels = np.array([m.kind for m in library])
    assert [m.kind for m in library[:4]] == ["walk"] * 4
    heights = {round(m.skeleton.body_height_m, 6) for m in library}
    assert len(heights) == len(library)
    vgpd = np.array([compute_gpd(m.canonical_positions()).var(axis=0) for m in library])
    d = ((vgpd[:, None] - vgpd[None]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    nn_accuracy = (labels[d.argmin(axis=1)] == labels).mean()
    assert nn_accuracy >= 0.9  # the classes are distinguishable
    same = labels[:, None] == labels[None]
    within = d[same & np.isfinite(d)]
    assert within.min() > 0  # instances of a class differ


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"kind": "dance"}, "kind"),
        ({"kind": "walk", "speed": 5.0}, "speed"),
        ({"kind": "walk", "style": 2.0}, "style"),
        ({"kind": "walk", "noise": -0.1}, "noise"),
        ({"kind": "walk", "side": "left"}, "side"),
        ({"kind": "walk", "fps": 0.0}, "fps"),
        ({"kind": "walk", "body_height_m": 3.0}, "body_height_m"),
    ],
)
def test_bad_parameters_raise_value_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        generate(**kwargs)


def test_side_is_drawn_from_the_seed_when_not_given():
    sides = {generate("kick", seed=s, n_frames=2).params["side"] for s in range(12)}
    assert sides == {"Left", "Right"}
    assert generate("kick", seed=0, n_frames=2, side="Right").params["side"] == "Right"


def test_marker_trajectories_are_rigid_on_their_segments():
    motion = generate("kick", seed=2, n_frames=30, noise=0.03)
    markers = motion.marker_trajectories("hdm05-cmu")
    assert {"LFWT", "RFWT", "LBWT", "RBWT", "LKNE", "RWRB", "C7", "CLAV"} <= set(markers)
    knee = motion.positions[:, J["LeftLeg"]]
    hip = motion.positions[:, J["LeftUpLeg"]]
    # LKNE rides on the thigh: its distances to the hip and knee centres never change.
    for centre in (knee, hip):
        distance = np.linalg.norm(markers["LKNE"] - centre, axis=-1)
        np.testing.assert_allclose(distance, distance[0], atol=1e-9)
    with pytest.raises(ValueError, match="marker_set"):
        motion.marker_trajectories("qualisys")


@settings(max_examples=8, deadline=None)
@given(
    kind=st.sampled_from(MOTION_KINDS),
    seed=st.integers(0, 2**31 - 1),
    order_seed=st.integers(0, 1000),
    speed=st.floats(0.5, 2.0),
    style=st.floats(-1.0, 1.0),
)
def test_random_motions_round_trip_through_both_exports(kind, seed, order_seed, speed, style):
    motion = generate(kind, seed=seed, n_frames=12, speed=speed, style=style, noise=0.05)
    truth = motion.canonical_positions()
    bvh = load_motion(motion.to_bvh(channel_order="random", seed=order_seed).encode())
    np.testing.assert_allclose(to_canonical(bvh).positions, truth, atol=1e-6)
    asf, amc = motion.to_asf_amc(random_axes=True, seed=order_seed)
    amc_motion = load_motion(amc.encode(), skeleton=asf.encode(), fps=motion.fps)
    np.testing.assert_allclose(to_canonical(amc_motion).positions, truth, atol=1e-6)
