"""Canonical skeleton: naming conventions, topology checks, overrides, and real clips."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kinemetric.errors import SkeletonMappingError
from kinemetric.io import load_motion
from kinemetric.io.bvh import read_bvh
from kinemetric.io.motion import Motion
from kinemetric.io.skeleton import (
    CANONICAL_JOINTS,
    CANONICAL_PARENTS,
    find_mapping,
    to_canonical,
)

from .helpers import NAMINGS, body_bvh, expected_body_mapping


def test_contract_constants():
    expected = ("root", "neck", "head", "lsho", "lelb", "lwri", "rsho", "relb", "rwri",
                "lhip", "lknee", "lank", "rhip", "rknee", "rank")  # fmt: skip
    assert expected == CANONICAL_JOINTS
    assert CANONICAL_PARENTS == (-1, 0, 1, 1, 3, 4, 1, 6, 7, 0, 9, 10, 0, 12, 13)


@pytest.mark.parametrize("naming", sorted(NAMINGS))
def test_naming_conventions_map_to_the_real_joints(naming):
    motion = read_bvh(body_bvh(naming), units="cm")
    canonical = to_canonical(motion)
    assert canonical.mapping == expected_body_mapping(naming)
    assert canonical.positions.shape == (motion.n_frames, 15, 3)
    index = [motion.joint_names.index(canonical.mapping[c]) for c in CANONICAL_JOINTS]
    np.testing.assert_array_equal(canonical.positions, motion.positions[:, index])
    assert canonical.fps == motion.fps and canonical.source is motion


def test_biovision_left_shoulder_is_the_shoulder_but_mixamo_left_shoulder_is_the_clavicle():
    bio = find_mapping(read_bvh(body_bvh("biovision"), units="cm"))
    mixamo = find_mapping(read_bvh(body_bvh("mixamo"), units="cm"))
    assert bio["lsho"] == "LeftShoulder" and bio["lelb"] == "LeftElbow"
    assert mixamo["lsho"] == "mixamorig:LeftArm"


def _renamed(motion: Motion, renames: dict[str, str]) -> Motion:
    names = tuple(renames.get(n, n) for n in motion.joint_names)
    return dataclasses.replace(motion, joint_names=names)


def test_unmappable_skeleton_lists_every_missing_joint():
    motion = read_bvh(body_bvh("bandai"), units="cm")
    broken = _renamed(motion, {"Head": "Kopf", "Hand_L": "Paw_L", "Foot_R": "Paw_R"})
    with pytest.raises(SkeletonMappingError) as info:
        to_canonical(broken)
    assert info.value.missing == ("head", "lwri", "rank")
    assert "head, lwri, rank" in info.value.message


def test_user_mapping_overrides_and_fills_gaps():
    motion = read_bvh(body_bvh("bandai"), units="cm")
    broken = _renamed(motion, {"Head": "Kopf"})
    canonical = to_canonical(broken, mapping={"head": "Kopf"})
    assert canonical.mapping["head"] == "Kopf"
    # An override also wins over a name that would have been found.
    moved = to_canonical(motion, mapping={"neck": "Chest"})
    assert moved.mapping["neck"] == "Chest"


def test_user_mapping_with_unknown_names_is_refused():
    motion = read_bvh(body_bvh("bandai"), units="cm")
    with pytest.raises(SkeletonMappingError) as info:
        to_canonical(motion, mapping={"head": "Nope"})
    assert info.value.missing == ("head",) and "'Nope'" in info.value.message
    with pytest.raises(SkeletonMappingError):
        to_canonical(motion, mapping={"pelvis": "Hips"})


def test_swapped_elbow_and_wrist_fail_the_topology_check():
    motion = read_bvh(body_bvh("bandai"), units="cm")
    with pytest.raises(SkeletonMappingError) as info:
        to_canonical(motion, mapping={"lelb": "Hand_L", "lwri": "LowerArm_L"})
    assert set(info.value.missing) >= {"lelb", "lwri"}
    assert "does not descend" in info.value.message


def test_neck_far_below_the_split_fails():
    motion = read_bvh(body_bvh("bandai"), units="cm")
    with pytest.raises(SkeletonMappingError) as info:
        to_canonical(motion, mapping={"neck": "Spine"})
    assert "neck" in info.value.missing


def test_canonical_names_map_to_themselves():
    positions = np.random.default_rng(0).normal(size=(3, 15, 3))
    motion = Motion(positions, CANONICAL_JOINTS, CANONICAL_PARENTS, 30.0, "joints")
    canonical = to_canonical(motion)
    assert canonical.mapping == {c: c for c in CANONICAL_JOINTS}
    np.testing.assert_array_equal(canonical.positions, positions)
    # A partial override keeps the identity for the other joints (and still checks topology).
    with pytest.raises(SkeletonMappingError):
        to_canonical(motion, mapping={"lelb": "lwri", "lwri": "lelb"})
    assert to_canonical(motion, mapping={"head": "head"}).mapping["lsho"] == "lsho"


# --------------------------------------------------------------------------------- real data


def _left_is_left(canonical, toe_left: np.ndarray, toe_right: np.ndarray) -> float:
    """Fraction of frames where the left hip lies on the person's left.

    The facing direction comes from the feet, not from the hips: toe minus ankle, averaged over
    the frames where that foot is on the ground (ankle within 5 cm of its lowest point; a
    swinging foot can point backwards in a sprint). The person's left is up x forward in a
    right-handed Y-up frame.
    """
    p = canonical.positions
    forward = np.zeros(3)
    for ankle, toe in ((p[:, 11], toe_left), (p[:, 14], toe_right)):
        stance = ankle[:, 1] <= ankle[:, 1].min() + 0.05
        forward += (toe - ankle)[stance].mean(axis=0)
    forward[1] = 0.0
    left = np.cross([0.0, 1.0, 0.0], forward)
    hips = p[:, 9] - p[:, 12]
    return float(np.mean(hips @ left > 0))


def _limb_lengths_constant(canonical) -> None:
    p = canonical.positions
    for a, b in [(3, 4), (4, 5), (6, 7), (7, 8), (9, 10), (10, 11), (12, 13), (13, 14)]:
        length = np.linalg.norm(p[:, a] - p[:, b], axis=1)
        assert np.ptp(length) <= 1e-6 * length.mean(), (CANONICAL_JOINTS[a], CANONICAL_JOINTS[b])


@pytest.mark.realdata
def test_hdm05_clip_maps_with_rigid_limbs_and_left_on_the_left(hdm05_squat):
    amc, asf = hdm05_squat
    motion = load_motion(amc, skeleton=asf)
    canonical = to_canonical(motion)
    assert canonical.mapping["lsho"] == "lhumerus" and canonical.mapping["neck"] == "lowerneck"
    _limb_lengths_constant(canonical)
    names = motion.joint_names
    toes_l = motion.positions[:, names.index("ltoes")]
    toes_r = motion.positions[:, names.index("rtoes")]
    assert _left_is_left(canonical, toes_l, toes_r) > 0.95


@pytest.mark.realdata
def test_bandai_clip_maps_with_rigid_limbs_and_left_on_the_left(bandai_dash):
    motion = load_motion(bandai_dash)
    canonical = to_canonical(motion)
    assert canonical.mapping["lsho"] == "UpperArm_L" and canonical.mapping["root"] == "Hips"
    _limb_lengths_constant(canonical)
    names = motion.joint_names
    toes_l = motion.positions[:, names.index("Toes_L")]
    toes_r = motion.positions[:, names.index("Toes_R")]
    assert _left_is_left(canonical, toes_l, toes_r) > 0.95
    # The dash runs forward: the feet point the way the root travels.
    travel = canonical.positions[-1, 0] - canonical.positions[0, 0]
    feet = (toes_l - canonical.positions[:, 11]).mean(axis=0)
    assert travel[[0, 2]] @ feet[[0, 2]] > 0


@pytest.mark.realdata
def test_every_dev_clip_parses_and_maps(dev_manifest, record_property):
    import time

    start = time.perf_counter()
    for row in dev_manifest:
        motion = load_motion(row["path"], skeleton=row["skeleton"] or None)
        canonical = to_canonical(motion)
        assert motion.n_frames == int(row["frames"]), row["path"]
        assert motion.fps == pytest.approx(float(row["fps"])), row["path"]
        assert motion.format == row["format"]
        assert np.isfinite(canonical.positions).all()
        height = np.ptp(canonical.positions[0, :, 1])
        assert 0.2 < height < 2.5, (row["path"], height)
        assert motion.up_axis == "y", row["path"]
        toes = ("ltoes", "rtoes") if motion.format == "amc" else ("Toes_L", "Toes_R")
        toe_l, toe_r = (motion.positions[:, motion.joint_names.index(t)] for t in toes)
        # One facing per clip: turning and lying-down clips score lower (the dev set's lowest
        # is 0.76, a lie-down), a mirrored reader scores near 0 on every clip.
        assert _left_is_left(canonical, toe_l, toe_r) > 0.7, row["path"]
    elapsed = time.perf_counter() - start
    record_property("all_dev_clips_s", round(elapsed, 2))
    assert len(dev_manifest) == 262
