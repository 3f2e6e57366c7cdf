"""Feature groups of a clip descriptor, and the exact share of a distance each group carries.

Every feature of every descriptor (:data:`~kinemetric.features.descriptor.DESCRIPTORS`) belongs
to exactly one :class:`FeatureGroup`, named in words a motion-capture engineer reads ("left arm
angles (variation)", "root speed", "turning"). The groups are:

- for the GPD-derived blocks ``vgpd`` (suffix "(variation)": how much the quantity varies over
  the clip) and ``pose_mean`` (suffix "(mean pose)"): one group per **kind** of GPD feature x
  **body part**. The kinds are joint positions (``J_c``), joint distances (``JJ_d``), joint
  directions (``JJ_o``), joint-line distances (``JL_d``), angles (line-line, ``LL_a``) and plane
  distances and angles (``JP_d``, ``LP_a``, ``PP_a``). The body part comes from the joints a
  feature involves (the joints of its pair, line(s) or plane(s), read from
  :func:`~kinemetric.features.gpd.feature_names`): the trunk joints (root, neck, head, shoulders,
  hips) belong to "torso/head", the elbow and wrist to their arm, the knee and ankle to their
  leg. A feature touching no limb is "torso/head", one limb that limb ("left arm"), and across
  limbs "arm-arm", "leg-leg", "arm-leg" (one arm and one leg) or "whole-body" (three or more).
- ``root_motion``: "root speed", "root speed variation", "turning", "root height", "travel
  direction" (:data:`ROOT_MOTION_GROUPS`);
- ``joint_speed``: "<part> speed" (mean and spread of the joints' speed) and "<part>
  acceleration", for the five regions;
- ``order``: "<part> pose over time" (the temporal pyramid of that region's joint positions).

``vgpd@1`` has 48 groups, ``motion@1`` 116.

The share of a distance (METHOD.md, "Explaining a distance"): with ``delta = s * (x_q - x_h)``
the scaled difference and ``M = W W^T`` the metric (``W^T`` = the model's ``components``; the
identity for the Euclidean metric), ``d^2 = delta^T M delta = sum_g c_g`` with
``c_g = delta_g^T (M delta)``, ``delta_g`` the group's part of ``delta``. The contributions are
exact (they sum to ``d^2`` to rounding) and may be negative under a learned metric: a group whose
difference cancels part of another group's in the embedding pulls the two clips together.

Examples
--------
>>> g = descriptor_groups("vgpd@1")
>>> len(g.groups), g.feature_group.shape
(48, (1683,))
>>> g.groups[int(g.feature_group[842])].name  # LL_a of the neck and head lines
'torso/head angles (variation)'
>>> import numpy as np
>>> delta = np.zeros((1, 1683))
>>> delta[0, [45, 842]] = 3.0, 4.0
>>> c = g.contributions(delta)
>>> float(c.sum()), sorted(float(v) for v in c[0] if v)
(25.0, [9.0, 16.0])
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from kinemetric.features.descriptor import (
    ROOT_MOTION_FEATURES,
    Descriptor,
    get_descriptor,
)
from kinemetric.features.gpd import N_JOINTS, feature_names

__all__ = [
    "BODY_PARTS",
    "GPD_KINDS",
    "JOINT_REGIONS",
    "ROOT_MOTION_GROUPS",
    "DescriptorGroups",
    "FeatureGroup",
    "descriptor_groups",
    "distance_shares",
]

#: Region of each canonical joint (``CANONICAL_JOINTS`` order): the trunk joints are "torso".
JOINT_REGIONS: tuple[str, ...] = (
    "torso",  # root
    "torso",  # neck
    "torso",  # head
    "torso",  # lsho
    "left_arm",  # lelb
    "left_arm",  # lwri
    "torso",  # rsho
    "right_arm",  # relb
    "right_arm",  # rwri
    "torso",  # lhip
    "left_leg",  # lknee
    "left_leg",  # lank
    "torso",  # rhip
    "right_leg",  # rknee
    "right_leg",  # rank
)

#: Body part key -> readable name, in the order groups are listed.
BODY_PARTS: dict[str, str] = {
    "torso": "torso/head",
    "left_arm": "left arm",
    "right_arm": "right arm",
    "left_leg": "left leg",
    "right_leg": "right leg",
    "arm_arm": "arm\u2013arm",
    "leg_leg": "leg\u2013leg",
    "arm_leg": "arm\u2013leg",
    "whole_body": "whole-body",
}

#: GPD family -> (kind key, readable kind); the three plane families form one kind.
GPD_KINDS: dict[str, tuple[str, str]] = {
    "J_c": ("positions", "joint positions"),
    "JJ_d": ("distances", "joint distances"),
    "JJ_o": ("directions", "joint directions"),
    "JL_d": ("line_distances", "joint\u2013line distances"),
    "LL_a": ("angles", "angles"),
    "JP_d": ("planes", "plane distances and angles"),
    "LP_a": ("planes", "plane distances and angles"),
    "PP_a": ("planes", "plane distances and angles"),
}

#: ``root_motion`` group key -> (readable name, its features of ``ROOT_MOTION_FEATURES``).
ROOT_MOTION_GROUPS: dict[str, tuple[str, tuple[str, ...]]] = {
    "speed": (
        "root speed",
        (
            "forward_speed_mean",
            "lateral_speed_mean",
            "vertical_speed_mean",
            "horizontal_speed_mean",
            "net_forward_per_s",
            "net_lateral_per_s",
        ),
    ),
    "speed_variation": (
        "root speed variation",
        ("forward_speed_std", "lateral_speed_std", "vertical_speed_std"),
    ),
    "turning": (
        "turning",
        (
            "yaw_rate_mean",
            "yaw_rate_std",
            "net_turn_per_s",
            "abs_yaw_rate_mean",
            "turn_per_body_size",
        ),
    ),
    "height": ("root height", ("height_mean", "height_std", "height_range")),
    "travel_direction": ("travel direction", ("travel_direction_cos", "travel_direction_sin")),
}

_GPD_BLOCK_SUFFIX = {"vgpd": "variation", "pose_mean": "mean pose"}
_LIMBS = ("left_arm", "right_arm", "left_leg", "right_leg")
_REGIONS = ("torso", *_LIMBS)
_FAMILY_RE = re.compile(r"^([A-Za-z_]+)\[(.*)\]$")


@dataclass(frozen=True)
class FeatureGroup:
    """One named group of a descriptor's features.

    Attributes
    ----------
    key : str
        Stable identifier, ``"<block>.<kind>.<part>"`` (``"vgpd.angles.left_arm"``) or
        ``"<block>.<name>"`` (``"root_motion.turning"``).
    name : str
        Readable, unique within a descriptor (``"left arm angles (variation)"``).
    block : str
        The descriptor block its features are in (``vgpd``, ``pose_mean``, ``root_motion``, ...).
    kind : str
        What its features measure (``angles``, ``speed``, ...).
    body_part : str or None
        Body part key of :data:`BODY_PARTS`, None for the root-motion groups.
    size : int
        Number of features.
    """

    key: str
    name: str
    block: str
    kind: str
    body_part: str | None
    size: int


@dataclass(frozen=True, eq=False)
class DescriptorGroups:
    """The partition of one descriptor's features into :class:`FeatureGroup` s.

    Attributes
    ----------
    descriptor : str
        The descriptor's key (``"motion@1"``).
    groups : tuple of FeatureGroup
        In a fixed order (blocks in vector order, then kind, then body part).
    feature_group : ndarray of shape (n_features,)
        intp, the index into ``groups`` of each feature.
    """

    descriptor: str
    groups: tuple[FeatureGroup, ...]
    feature_group: np.ndarray

    def __post_init__(self) -> None:
        order = np.argsort(self.feature_group, kind="stable")
        counts = np.bincount(self.feature_group, minlength=len(self.groups))
        if counts.shape[0] != len(self.groups) or np.any(counts == 0):
            raise ValueError(f"{self.descriptor}: every group must hold at least one feature")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.intp)
        object.__setattr__(self, "_order", order)
        object.__setattr__(self, "_starts", starts)

    @property
    def n_features(self) -> int:
        """Length of the descriptor's vector."""
        return int(self.feature_group.shape[0])

    def members(self, group: int) -> np.ndarray:
        """Feature indices (ascending, intp) of ``groups[group]``."""
        return np.flatnonzero(self.feature_group == group)

    def contributions(self, delta: np.ndarray, components: np.ndarray | None = None) -> np.ndarray:
        """Split squared distances exactly among the groups.

        Parameters
        ----------
        delta : ndarray of shape (n_clips, n_features) or (n_features,)
            Scaled differences ``feature_scale * (x_query - x_hit)``.
        components : ndarray of shape (n_components, n_features), optional
            ``W^T`` of a learned metric (``y = (x * s) @ components.T``); None for the Euclidean
            metric on the scaled vectors (``M`` = identity).

        Returns
        -------
        ndarray of shape (n_clips, n_groups)
            float64 ``c_g = delta_g^T M delta`` with ``M = components.T @ components``; each
            row sums to the squared distance ``|components @ delta|^2`` (``|delta|^2`` without
            components) to rounding. Entries are ``>= 0`` for the Euclidean metric and may be
            negative for a learned one.

        Raises
        ------
        ValueError
            When ``delta`` or ``components`` do not have ``n_features`` columns.
        """
        d = np.asarray(delta, dtype=np.float64)
        if d.ndim == 1:
            d = d[None, :]
        if d.ndim != 2 or d.shape[1] != self.n_features:
            raise ValueError(
                f"delta has shape {np.shape(delta)}, expected (n_clips, {self.n_features}) for "
                f"{self.descriptor}"
            )
        if components is None:
            per_feature = d * d
        else:
            c = np.asarray(components, dtype=np.float64)
            if c.ndim != 2 or c.shape[1] != self.n_features:
                raise ValueError(
                    f"components has shape {c.shape}, expected (n_components, "
                    f"{self.n_features}) for {self.descriptor}"
                )
            z = d @ c.T  # (n_clips, n_components): the embedded difference
            per_feature = d * (z @ c)  # delta_f (M delta)_f, (n_clips, n_features)
        order: np.ndarray = self._order  # type: ignore[attr-defined]
        starts: np.ndarray = self._starts  # type: ignore[attr-defined]
        return np.add.reduceat(per_feature[:, order], starts, axis=1)


def _part(joints: set[int]) -> str:
    """Body part key of a feature involving ``joints``."""
    limbs = {JOINT_REGIONS[j] for j in joints} - {"torso"}
    if not limbs:
        return "torso"
    if len(limbs) == 1:
        return limbs.pop()
    if len(limbs) > 2:
        return "whole_body"
    if limbs == {"left_arm", "right_arm"}:
        return "arm_arm"
    if limbs == {"left_leg", "right_leg"}:
        return "leg_leg"
    return "arm_leg"


@lru_cache(maxsize=1)
def _gpd_labels() -> tuple[tuple[str, str], ...]:
    """(kind key, body part key) of each of the 1683 GPD features."""
    out = []
    for name in feature_names():
        m = _FAMILY_RE.match(name)
        if m is None or m.group(1) not in GPD_KINDS:  # pragma: no cover - feature_names changed
            raise ImportError(f"GPD feature name {name!r} is not understood by the groups")
        joints = {int(v) for v in re.findall(r"\d+", m.group(2))}
        if not joints or max(joints) >= N_JOINTS:  # pragma: no cover - feature_names changed
            raise ImportError(f"GPD feature name {name!r} names no canonical joint")
        out.append((GPD_KINDS[m.group(1)][0], _part(joints)))
    return tuple(out)


_KIND_NAMES = {key: readable for key, readable in GPD_KINDS.values()}
_KIND_ORDER = tuple(dict.fromkeys(key for key, _ in GPD_KINDS.values()))


_Label = tuple[str, str, str | None]  # (group key, readable name, body part key)


def _block_labels(block: str, size: int) -> list[_Label]:
    """(group key, readable name, body part) of each feature of one descriptor block."""
    labels: list[_Label] = []
    if block in _GPD_BLOCK_SUFFIX:
        suffix = _GPD_BLOCK_SUFFIX[block]
        for kind, part in _gpd_labels():
            name = f"{BODY_PARTS[part]} {_KIND_NAMES[kind]} ({suffix})"
            labels.append((f"{block}.{kind}.{part}", name, part))
    elif block == "root_motion":
        where = {f: g for g, (_, feats) in ROOT_MOTION_GROUPS.items() for f in feats}
        for f in ROOT_MOTION_FEATURES:
            labels.append((f"{block}.{where[f]}", ROOT_MOTION_GROUPS[where[f]][0], None))
    elif block == "joint_speed":  # mean speed, speed spread, mean acceleration; 15 joints each
        for stat in ("speed", "speed", "acceleration"):
            for j in range(N_JOINTS):
                part = JOINT_REGIONS[j]
                labels.append((f"{block}.{stat}.{part}", f"{BODY_PARTS[part]} {stat}", part))
    elif block == "order":  # segments x the 45 J_c coordinates (joint-major)
        for i in range(size):
            part = JOINT_REGIONS[(i % (3 * N_JOINTS)) // 3]
            labels.append((f"{block}.{part}", f"{BODY_PARTS[part]} pose over time", part))
    else:  # pragma: no cover - a new block needs its groups
        raise ValueError(f"block {block!r} has no feature groups")
    return labels


def _sort_key(block_rank: int, key: str) -> tuple[int, int, int]:
    parts = key.split(".")
    part_rank = {p: i for i, p in enumerate(BODY_PARTS)}
    if len(parts) == 3:
        kinds = {k: i for i, k in enumerate((*_KIND_ORDER, "speed", "acceleration"))}
        return block_rank, kinds[parts[1]], part_rank[parts[2]]
    if parts[1] in part_rank:
        return block_rank, 0, part_rank[parts[1]]
    return block_rank, list(ROOT_MOTION_GROUPS).index(parts[1]), 0


@lru_cache(maxsize=8)
def _groups_of(key: str) -> DescriptorGroups:
    spec: Descriptor = get_descriptor(key)
    labels: list[tuple[str, str, str, str | None]] = []
    for block in spec.blocks:
        labels += [(block.name, *lab) for lab in _block_labels(block.name, block.size)]
    if len(labels) != spec.n_features:  # pragma: no cover - a block's layout changed
        raise ValueError(f"{key}: {len(labels)} feature labels for {spec.n_features} features")
    ranks = {b.name: i for i, b in enumerate(spec.blocks)}
    keys = sorted({lab[1] for lab in labels}, key=lambda k: _sort_key(ranks[k.split(".")[0]], k))
    index = {k: i for i, k in enumerate(keys)}
    info = {lab[1]: lab for lab in labels}
    feature_group = np.array([index[lab[1]] for lab in labels], dtype=np.intp)
    sizes = np.bincount(feature_group, minlength=len(keys))
    groups = tuple(
        FeatureGroup(
            key=k,
            name=info[k][2],
            block=info[k][0],
            kind=k.split(".")[1],
            body_part=info[k][3],
            size=int(sizes[i]),
        )
        for i, k in enumerate(keys)
    )
    feature_group.flags.writeable = False
    return DescriptorGroups(descriptor=spec.key, groups=groups, feature_group=feature_group)


def descriptor_groups(descriptor: str | Descriptor) -> DescriptorGroups:
    """Return the feature groups of a descriptor.

    Parameters
    ----------
    descriptor : str or Descriptor
        ``"motion"``, ``"motion@1"``, ``"vgpd@1"``, ... (as
        :func:`~kinemetric.features.descriptor.get_descriptor` takes).

    Returns
    -------
    DescriptorGroups
        Built once per descriptor and cached (immutable).

    Raises
    ------
    ValueError
        For a descriptor :func:`~kinemetric.features.descriptor.get_descriptor` does not know.
    """
    return _groups_of(get_descriptor(descriptor).key)


def distance_shares(contributions: np.ndarray) -> np.ndarray:
    """Turn group contributions into signed shares of the squared distance.

    Parameters
    ----------
    contributions : ndarray of shape (n_clips, n_groups)
        From :meth:`DescriptorGroups.contributions`.

    Returns
    -------
    ndarray of shape (n_clips, n_groups)
        ``c_g / sum(c)``: each row sums to 1 (to rounding); a row whose squared distance is not
        positive (two identical vectors) is all zeros: nothing to explain.
    """
    c = np.asarray(contributions, dtype=np.float64)
    total = c.sum(axis=1, keepdims=True)  # (n_clips, 1) the squared distances
    out = np.zeros_like(c)
    np.divide(c, total, out=out, where=total > 0)
    return out
