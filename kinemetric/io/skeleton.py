"""The 15-joint canonical skeleton of METHOD.md section 1, and the mapping onto it.

A source joint is found by name, then the whole mapping is checked against the skeleton's tree.

Names
-----
Names are compared after normalisation: lower case, any namespace up to the last ``:`` dropped
(``mixamorig:LeftArm``), a leading ``mixamorig`` dropped, and every character that is not a letter
or a digit removed (``UpperArm_L`` -> ``upperarml``). A sided joint matches ``left<part>``,
``l<part>``, ``<part>left`` or ``<part>l`` exactly (right alike), so ``lowerleg`` never reads as a
left ``owerleg``. A joint named exactly like a canonical joint (``lsho``) is that joint; otherwise,
for each canonical joint the parts are tried in order, and the first part some source joint has
wins:

========  ====================================================================
root      hips, hip, pelvis, root
neck      lowerneck, neck
head      head
shoulder  humerus, arm, uparm, upperarm, shldr, shoulder
elbow     radius, forearm, lowarm, lowerarm, elbow
wrist     wrist, hand
hip       femur, upleg, upperleg, thigh, hip
knee      tibia, leg, lowleg, lowerleg, shin, knee
ankle     foot, ankle
========  ====================================================================

This handles HDM05/CMU ASF (``lhumerus``: the start of a bone is the end of its parent bone, so
``lhumerus`` is the shoulder), CMU BVH in Mixamo/Holden naming (``LeftArm``; its
``LeftShoulder`` is the clavicle), Daz/cgspeed (``lShldr``, ``lThigh``, ``lShin``), Bandai Namco
(``UpperArm_L``; ``Shoulder_L`` is the clavicle) and Biovision (``LeftShoulder`` is the real
shoulder when there is no ``LeftArm``, the clavicle being ``LeftCollar``).

Topology
--------
The mapping must then satisfy: each elbow descends from its shoulder and each wrist from its
elbow; each knee from its hip and each ankle from its knee; shoulders, hips and neck descend from
the root; the head descends from the neck; and the neck is the split point of the two arm chains
(the lowest common ancestor of the shoulders) or the joint just above it.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from kinemetric.errors import SkeletonMappingError
from kinemetric.io.motion import Motion

__all__ = [
    "CANONICAL_JOINTS",
    "CANONICAL_PARENTS",
    "CanonicalMotion",
    "find_mapping",
    "to_canonical",
]

CANONICAL_JOINTS = ("root", "neck", "head", "lsho", "lelb", "lwri", "rsho", "relb", "rwri",
                    "lhip", "lknee", "lank", "rhip", "rknee", "rank")  # fmt: skip
"""Names of the 15 canonical joints, in index order."""

CANONICAL_PARENTS = (-1, 0, 1, 1, 3, 4, 1, 6, 7, 0, 9, 10, 0, 12, 13)
"""Parent index of each canonical joint (``-1`` for the root)."""


@dataclass(frozen=True, eq=False)
class CanonicalMotion:
    """A motion on the 15 canonical joints.

    Parameters
    ----------
    positions : ndarray of shape (n_frames, 15, 3)
        World positions of :data:`CANONICAL_JOINTS` in metres, Y-up.
    fps : float
        Frames per second.
    mapping : dict of str to str
        Canonical joint name -> source joint name.
    source : Motion
        The motion the joints were taken from.
    """

    positions: np.ndarray
    fps: float
    mapping: dict[str, str]
    source: Motion

    @property
    def n_frames(self) -> int:
        """Number of frames."""
        return int(self.positions.shape[0])


_UNSIDED_PARTS: dict[str, tuple[str, ...]] = {
    "root": ("hips", "hip", "pelvis", "root"),
    "neck": ("lowerneck", "neck"),
    "head": ("head",),
}
_SIDED_PARTS: dict[str, tuple[str, ...]] = {
    "sho": ("humerus", "arm", "uparm", "upperarm", "shldr", "shoulder"),
    "elb": ("radius", "forearm", "lowarm", "lowerarm", "elbow"),
    "wri": ("wrist", "hand"),
    "hip": ("femur", "upleg", "upperleg", "thigh", "hip"),
    "knee": ("tibia", "leg", "lowleg", "lowerleg", "shin", "knee"),
    "ank": ("foot", "ankle"),
}
_SIDE_WORDS = {"l": ("left", "l"), "r": ("right", "r")}
_NOT_ALNUM = re.compile(r"[^0-9a-z]+")
_CHAINS = (
    ("lsho", "lelb"), ("lelb", "lwri"), ("rsho", "relb"), ("relb", "rwri"),
    ("lhip", "lknee"), ("lknee", "lank"), ("rhip", "rknee"), ("rknee", "rank"),
    ("root", "neck"), ("root", "lsho"), ("root", "rsho"), ("root", "lhip"), ("root", "rhip"),
    ("neck", "head"),
)  # fmt: skip


def _normalize(name: str) -> str:
    text = name.lower().rsplit(":", 1)[-1]
    text = _NOT_ALNUM.sub("", text)
    if text.startswith("mixamorig") and len(text) > len("mixamorig"):
        text = text[len("mixamorig") :]
    return text


def _candidates(canonical: str) -> list[set[str]]:
    """Normalised names that match ``canonical``, one set per part, most preferred first."""
    if canonical in _UNSIDED_PARTS:
        return [{part} for part in _UNSIDED_PARTS[canonical]]
    side, kind = canonical[0], canonical[1:]
    return [
        {f"{w}{part}" for w in _SIDE_WORDS[side]} | {f"{part}{w}" for w in _SIDE_WORDS[side]}
        for part in _SIDED_PARTS[kind]
    ]


def _auto_mapping(joint_names: tuple[str, ...]) -> tuple[dict[str, str], list[str]]:
    normalized: dict[str, str] = {}
    for joint in joint_names:  # the first joint of a normalised name wins
        normalized.setdefault(_normalize(joint), joint)
    found: dict[str, str] = {}
    missing: list[str] = []
    exact = set(joint_names)
    for canonical in CANONICAL_JOINTS:
        if canonical in exact:  # a joint named like the canonical joint is that joint
            found[canonical] = canonical
            continue
        for names in _candidates(canonical):
            hit = next((normalized[n] for n in sorted(names) if n in normalized), None)
            if hit is not None:
                found[canonical] = hit
                break
        else:
            missing.append(canonical)
    return found, missing


def _ancestors(parents: tuple[int, ...], joint: int) -> list[int]:
    """Ancestors of ``joint`` from its parent up to its root."""
    chain: list[int] = []
    seen = {joint}
    parent = parents[joint]
    while parent >= 0 and parent not in seen:
        chain.append(parent)
        seen.add(parent)
        parent = parents[parent]
    return chain


def _check_topology(motion: Motion, mapping: dict[str, str]) -> None:
    index = {n: i for i, n in enumerate(motion.joint_names)}
    parents = tuple(motion.parents)
    joint = {c: index[s] for c, s in mapping.items()}
    ancestors = {c: _ancestors(parents, j) for c, j in joint.items()}
    problems: list[str] = []
    bad: set[str] = set()
    for upper, lower in _CHAINS:
        if joint[upper] not in ancestors[lower]:
            problems.append(
                f"{lower} ({mapping[lower]!r}) does not descend from {upper} ({mapping[upper]!r})"
            )
            bad.update((upper, lower))
    left, right = joint["lsho"], joint["rsho"]
    left_line = [left, *ancestors["lsho"]]
    right_set = {right, *ancestors["rsho"]}
    split = next((j for j in left_line if j in right_set), None)
    neck = joint["neck"]
    if split is None:
        problems.append("the two shoulders have no common ancestor")
        bad.update(("lsho", "rsho"))
    elif neck != split and parents[neck] != split:
        problems.append(
            f"neck ({mapping['neck']!r}) is neither the split of the arm chains "
            f"({motion.joint_names[split]!r}) nor the joint just above it"
        )
        bad.add("neck")
    if problems:
        raise SkeletonMappingError(
            f"skeleton of {motion.name or 'the motion'} maps by name but not by topology: "
            + "; ".join(problems),
            missing=tuple(c for c in CANONICAL_JOINTS if c in bad),
            path=motion.name,
        )


def find_mapping(motion: Motion, mapping: Mapping[str, str] | None = None) -> dict[str, str]:
    """Find the source joint of each canonical joint.

    Parameters
    ----------
    motion : Motion
        The parsed motion.
    mapping : mapping of str to str, optional
        Canonical name -> source joint name, overriding the name search for those joints.

    Returns
    -------
    dict of str to str
        Canonical name -> source joint name for all 15 joints, in :data:`CANONICAL_JOINTS` order.

    Raises
    ------
    SkeletonMappingError
        When some canonical joints cannot be found (``missing`` lists them all), a given name is
        not a joint of the motion, or the mapping contradicts the skeleton's tree.
    """
    names = tuple(motion.joint_names)
    user = dict(mapping or {})
    unknown_keys = sorted(k for k in user if k not in CANONICAL_JOINTS)
    if unknown_keys:
        raise SkeletonMappingError(
            f"mapping names unknown canonical joints {unknown_keys}; expected some of "
            f"{', '.join(CANONICAL_JOINTS)}",
            missing=(),
            path=motion.name,
        )
    absent = {c: s for c, s in user.items() if s not in set(names)}
    if absent:
        shown = ", ".join(f"{c} -> {s!r}" for c, s in absent.items())
        raise SkeletonMappingError(
            f"mapping names joints the motion does not have: {shown}",
            missing=tuple(c for c in CANONICAL_JOINTS if c in absent),
            path=motion.name,
        )
    if not user and set(CANONICAL_JOINTS) <= set(names):
        return {c: c for c in CANONICAL_JOINTS}  # already canonical (C3D, joint arrays)
    found, missing = _auto_mapping(names)
    found.update(user)
    missing = [c for c in missing if c not in user]
    if missing:
        shown = ", ".join(names[:40]) + (" ..." if len(names) > 40 else "")
        raise SkeletonMappingError(
            f"cannot map the skeleton of {motion.name or 'the motion'} onto the canonical joints: "
            f"no joint found for {', '.join(missing)} (joints: {shown}); rename the joints "
            "after a supported naming (README, 'Motion formats'), or from Python pass "
            "mapping= to name them",
            missing=tuple(missing),
            path=motion.name,
        )
    result = {c: found[c] for c in CANONICAL_JOINTS}
    _check_topology(motion, result)
    return result


def to_canonical(motion: Motion, mapping: Mapping[str, str] | None = None) -> CanonicalMotion:
    """Map a motion onto the 15 canonical joints.

    Parameters
    ----------
    motion : Motion
        The parsed motion.
    mapping : mapping of str to str, optional
        Canonical name -> source joint name; overrides the name search for the joints it gives.

    Returns
    -------
    CanonicalMotion
        ``positions`` of shape (n_frames, 15, 3), metres, Y-up. For a C3D motion (whose joints
        are already canonical) ``mapping`` names the marker group of each joint.

    Raises
    ------
    SkeletonMappingError
        See :func:`find_mapping`.
    """
    result = find_mapping(motion, mapping)
    index = {n: i for i, n in enumerate(motion.joint_names)}
    columns = [index[result[c]] for c in CANONICAL_JOINTS]
    positions = np.ascontiguousarray(motion.positions[:, columns, :])  # (n_frames, 15, 3)
    if motion.marker_groups and mapping is None:  # C3D joints are marker-group centres
        result = {c: motion.marker_groups.get(c, s) for c, s in result.items()}
    return CanonicalMotion(positions=positions, fps=motion.fps, mapping=result, source=motion)
