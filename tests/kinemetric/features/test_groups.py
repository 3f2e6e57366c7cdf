"""Feature groups: every feature in exactly one named group, exact shares of a distance."""

from __future__ import annotations

import re

import numpy as np
import pytest

from kinemetric.features.descriptor import (
    DESCRIPTORS,
    ROOT_MOTION_FEATURES,
    fit_descriptor_scale,
    get_descriptor,
)
from kinemetric.features.gpd import BLOCK_OFFSETS, LINES, PLANES, feature_names
from kinemetric.features.groups import (
    BODY_PARTS,
    JOINT_REGIONS,
    descriptor_groups,
    distance_shares,
)

KEYS = [d.key for d in DESCRIPTORS.values()]


@pytest.mark.parametrize("key", KEYS)
def test_every_feature_is_in_exactly_one_group(key):
    spec = get_descriptor(key)
    g = descriptor_groups(key)
    assert g.descriptor == key and g.n_features == spec.n_features
    assert g.feature_group.shape == (spec.n_features,)
    assert g.feature_group.min() == 0 and g.feature_group.max() == len(g.groups) - 1
    members = [g.members(i) for i in range(len(g.groups))]
    flat = np.concatenate(members)
    assert np.array_equal(np.sort(flat), np.arange(spec.n_features))  # a partition
    assert [m.size for m in members] == [grp.size for grp in g.groups]
    assert all(m.size > 0 for m in members)


@pytest.mark.parametrize("key", KEYS)
def test_group_names_and_keys_are_unique_and_readable(key):
    g = descriptor_groups(key)
    names = [grp.name for grp in g.groups]
    assert len(set(names)) == len(names)
    assert len({grp.key for grp in g.groups}) == len(names)
    for grp in g.groups:
        assert re.fullmatch(r"[a-z/\u2013 \-()]+", grp.name), grp.name  # words, no codes
        assert "_" not in grp.name and grp.key.split(".")[0] == grp.block
    assert 24 <= len(g.groups) <= 150


@pytest.mark.parametrize("key", KEYS)
def test_groups_stay_inside_one_descriptor_block(key):
    g = descriptor_groups(key)
    slices = get_descriptor(key).block_slices()
    for i, grp in enumerate(g.groups):
        m = g.members(i)
        sl = slices[grp.block]
        assert m.min() >= sl.start and m.max() < sl.stop, grp.key


def test_the_counts_the_docs_state():
    assert len(descriptor_groups("vgpd@1").groups) == 48
    assert len(descriptor_groups("motion@1").groups) == 116


def _named(key, name):
    g = descriptor_groups(key)
    return next(i for i, grp in enumerate(g.groups) if grp.name == name)


def test_known_features_land_in_the_right_groups():
    g = descriptor_groups("vgpd@1")
    names = feature_names()
    where = {n: g.groups[int(g.feature_group[i])].name for i, n in enumerate(names)}
    assert where["JJ_d[4,5]"] == "left arm joint distances (variation)"  # lelb-lwri
    assert where["JJ_d[3,6]"] == "torso/head joint distances (variation)"  # shoulder width
    assert where["JJ_d[5,8]"] == "arm\u2013arm joint distances (variation)"  # hand to hand
    assert where["JJ_d[2,8]"] == "right arm joint distances (variation)"  # right hand-head
    assert where["JJ_d[10,11]"] == "left leg joint distances (variation)"  # knee-ankle
    assert where["J_c[j=14,y]"] == "right leg joint positions (variation)"
    assert where["LL_a[(3,4),(4,5)]"] == "left arm angles (variation)"  # the elbow angle
    assert where["LL_a[(4,5),(10,11)]"] == "arm\u2013leg angles (variation)"
    assert where["PP_a[(1,9,12),(0,3,6)]"] == "torso/head plane distances and angles (variation)"
    assert where["JL_d[l=(5,14),j=11]"] == "whole-body joint\u2013line distances (variation)"


def test_gpd_groups_follow_the_joints_of_each_feature():
    # the independent spelling of each feature's joints, from the layout tables themselves
    g = descriptor_groups("vgpd@1")
    names = feature_names()
    limbs_of = {"left_arm", "right_arm", "left_leg", "right_leg"}
    for i, name in enumerate(names):
        joints = {int(v) for v in re.findall(r"\d+", name.split("[", 1)[1])}
        grp = g.groups[int(g.feature_group[i])]
        limbs = {JOINT_REGIONS[j] for j in joints} & limbs_of
        if not limbs:
            assert grp.body_part == "torso", name
        elif len(limbs) == 1:
            assert grp.body_part == next(iter(limbs)), name
        else:
            assert grp.body_part in ("arm_arm", "leg_leg", "arm_leg", "whole_body"), name
    # every line and plane is spelled with its joints in the names used above
    assert all(f"l={LINES[0]}".replace(" ", "") in n for n in names[465:478])
    assert f"PP_a[{PLANES[0]},{PLANES[1]}]".replace(" ", "") == names[BLOCK_OFFSETS["PP_a"][0]]


def test_motion_blocks_have_their_own_groups():
    g = descriptor_groups("motion@1")
    sl = get_descriptor("motion@1").block_slices()
    rm = {g.groups[int(g.feature_group[sl["root_motion"].start + i])].name: f
          for i, f in enumerate(ROOT_MOTION_FEATURES)}  # fmt: skip
    assert {"root speed", "turning", "root height", "travel direction"} <= set(rm)
    assert rm["turning"] in ("yaw_rate_mean", "yaw_rate_std", "net_turn_per_s",
                             "abs_yaw_rate_mean", "turn_per_body_size")  # fmt: skip
    js = sl["joint_speed"]
    assert g.groups[int(g.feature_group[js.start + 5])].name == "left arm speed"  # lwri mean
    assert g.groups[int(g.feature_group[js.start + 30 + 13])].name == "right leg acceleration"
    order = sl["order"]
    assert g.groups[int(g.feature_group[order.start + 45 + 3 * 8])].name == (
        "right arm pose over time"
    )  # rwri x in the second half
    assert g.groups[int(g.feature_group[sl["pose_mean"].start + 842])].name == (
        "torso/head angles (mean pose)"
    )
    assert set(BODY_PARTS) >= {grp.body_part for grp in g.groups if grp.body_part}


@pytest.mark.parametrize("key", KEYS)
def test_contributions_sum_to_the_squared_distance(key, rng):
    g = descriptor_groups(key)
    n = g.n_features
    delta = rng.normal(size=(7, n)) * rng.random(n)
    components = rng.normal(size=(5, n))
    c = g.contributions(delta, components)
    d2 = ((delta @ components.T) ** 2).sum(axis=1)
    assert c.shape == (7, len(g.groups))
    np.testing.assert_allclose(c.sum(axis=1), d2, rtol=1e-9)
    assert (c < 0).any()  # a learned metric's contributions can be negative: they are kept
    ce = g.contributions(delta)
    np.testing.assert_allclose(ce.sum(axis=1), (delta**2).sum(axis=1), rtol=1e-12)
    assert (ce >= 0).all()
    # by definition: c_g = delta_g^T M delta
    m = components.T @ components
    for gi in (0, len(g.groups) // 2, len(g.groups) - 1):
        idx = g.members(gi)
        np.testing.assert_allclose(c[:, gi], np.einsum("ij,ij->i", delta[:, idx],
                                   (delta @ m)[:, idx]), rtol=1e-9, atol=1e-9)  # fmt: skip
    # one vector gives one row
    np.testing.assert_allclose(g.contributions(delta[0], components)[0], c[0])


def test_shares_sum_to_one_and_zero_distance_has_no_shares(rng):
    g = descriptor_groups("vgpd@1")
    delta = rng.normal(size=(3, 1683))
    delta[1] = 0.0
    s = distance_shares(g.contributions(delta))
    np.testing.assert_allclose(s.sum(axis=1), [1.0, 0.0, 1.0], atol=1e-12)
    assert not s[1].any()


def test_bad_shapes_are_refused():
    g = descriptor_groups("vgpd@1")
    with pytest.raises(ValueError, match=r"expected \(n_clips, 1683\)"):
        g.contributions(np.zeros((2, 3655)))
    with pytest.raises(ValueError, match="components has shape"):
        g.contributions(np.zeros((2, 1683)), np.zeros((4, 10)))
    with pytest.raises(ValueError, match="unknown descriptor"):
        descriptor_groups("nope")


@pytest.fixture(scope="module")
def dev_motion_model(dev_manifest):
    """A real model: motion@1 vectors of 16 dev clips of four classes, scale fitted, trained."""
    from kinemetric.learn.trace_ratio import SemiSupervisedTraceRatio
    from kinemetric.pipeline import extract_features

    classes = ("raise_left_hand", "raise_right_hand", "walk", "bow")
    rows = [r for c in classes for r in [r for r in dev_manifest if r["label"] == c][:4]]
    feats = [extract_features(r["path"], skeleton=r["skeleton"] or None) for r in rows]
    X = np.stack([f.vector for f in feats])
    sketches = np.stack([f.sketch for f in feats])
    counts = np.array([f.n_frames_used for f in feats])
    scale = fit_descriptor_scale("motion@1", X, sketches, counts)
    y = np.array([r["label"] for r in rows])
    y_fit = y.copy()
    y_fit[::4] = "-1"  # one clip of each class unlabeled: the semi-supervised terms are used
    model = SemiSupervisedTraceRatio(n_components=6, norm="none").fit(X * scale, y_fit)
    return X, y, scale, model.components_


@pytest.mark.realdata
def test_shares_are_exact_on_a_real_trained_model(dev_motion_model):
    X, y, scale, components = dev_motion_model
    g = descriptor_groups("motion@1")
    emb = (X * scale) @ components.T
    delta = (X[0] - X[1:]) * scale  # the first clip against every other
    c = g.contributions(delta, components)
    d2 = ((emb[0] - emb[1:]) ** 2).sum(axis=1)
    np.testing.assert_allclose(c.sum(axis=1), d2, rtol=1e-9)
    np.testing.assert_allclose(distance_shares(c).sum(axis=1), 1.0, atol=1e-12)
    ce = g.contributions(delta)
    np.testing.assert_allclose(ce.sum(axis=1), (delta**2).sum(axis=1), rtol=1e-12)


@pytest.mark.realdata
def test_a_left_hand_raise_differs_from_a_right_one_in_the_arms(dev_motion_model):
    X, y, scale, _ = dev_motion_model
    g = descriptor_groups("motion@1")
    left = np.flatnonzero(y == "raise_left_hand")
    right = np.flatnonzero(y == "raise_right_hand")
    delta = (X[left] - X[right]) * scale
    shares = distance_shares(g.contributions(delta))
    arms = [i for i, grp in enumerate(g.groups) if grp.body_part in ("left_arm", "right_arm")]
    # the arm groups hold a larger share of these distances than of a walk-bow one
    walk, bow = np.flatnonzero(y == "walk"), np.flatnonzero(y == "bow")
    other = distance_shares(g.contributions((X[walk] - X[bow]) * scale))
    assert shares[:, arms].sum(axis=1).mean() > other[:, arms].sum(axis=1).mean()
