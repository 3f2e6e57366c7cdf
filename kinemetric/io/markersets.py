"""Marker sets: how C3D marker trajectories give the 15 canonical joints (METHOD.md sec 1).

A :class:`MarkerSet` names the markers it needs and computes joint centres from them. The C3D
reader tries :data:`MARKER_SETS` in order and takes the first whose required markers are all
labelled in the file. Labels are compared after :func:`normalize_label`: the subject prefix
(``"Subject:LASI"``) is dropped, the rest upper-cased and stripped of everything but letters and
digits, so ``"l_asi"`` and ``"LASI"`` are the same marker.

Supported sets, in the order they are tried:

``canonical``
    Points already labelled with the canonical joint names (``root``, ``lsho``…) or a common
    alias (``pelvis``/``hips``, ``LeftShoulder``, ``ShoulderLeft``, ``l_knee``…); their positions
    are taken as the joint centres.
``plug-in-gait``
    Vicon Plug-in Gait full body: ``LASI RASI LPSI RPSI`` (pelvis), ``LKNE LANK`` (lateral knee
    and ankle), ``LSHO LELB LWRA LWRB`` (acromion, lateral epicondyle, wrist bar),
    ``C7 CLAV`` and ``LFHD RFHD LBHD RBHD``, and their right-side twins.
``plug-in-gait-sacr``
    The same with one ``SACR`` marker instead of ``LPSI``/``RPSI``.
``hdm05-cmu``
    The 41-marker set of the HDM05 and CMU C3D files: as Plug-in Gait, but with the waist-belt
    markers ``LFWT RFWT LBWT RBWT`` on the pelvis. We assume the front waist markers stand in for
    the anterior superior iliac spines and the back ones for the posterior spines.

Joint centres, the same rule for every marker-based set (all offsets in metres):

- **hips**: Harrington et al. (2007, J. Biomech. 40:595) regression in the pelvis frame
  (origin mid-ASIS; z from left to right ASIS; x anterior, in the plane of the ASIS and the
  mid-PSIS; y = z × x superior), with pelvis width PW = |RASI − LASI| and depth PD =
  |mid-ASIS − mid-PSIS|: x = −0.24 PD − 9.9 mm, y = −0.30 PW − 10.9 mm, z = ±(0.33 PW + 7.3 mm),
  + for the right hip.
- **root**: the midpoint of the two hip centres (where ASF and BVH roots sit).
- **knees / ankles**: the midpoint of the lateral and medial markers when a medial marker is
  labelled (``LKNM``/``LMKNE``…, ``LMED``/``LMMA``…); otherwise the lateral marker moved medially
  along the pelvis's left-right axis by half a typical joint width plus a marker radius
  (knee 100 mm + 14 mm marker: 57 mm; ankle 70 mm + 14 mm: 42 mm).
- **elbows**: the midpoint of lateral and medial epicondyle markers when ``LELM``/``LMEL`` is
  labelled; otherwise a hinge rule: the centre E lies d = (70 mm + 14 mm) / 2 = 42 mm from
  ``LELB`` along the flexion axis, which is perpendicular to the upper arm (shoulder centre S to
  E) and to the forearm (E to wrist centre W): ``(LELB − E)·(E − S) = 0``,
  ``(LELB − E)·(W − E) = 0``, ``|LELB − E| = d``. Of the two solutions, the medial one is on the
  side of ``(E − S) × (W − E)`` for the left arm (the elbow bends one way only) and of its
  opposite for the right; with a nearly straight arm both coincide. This holds for any arm
  orientation (overhead, across the body); where the equations have no solution (a marker
  closer to the arm axis than d) the closest point is taken.
- **wrists**: the midpoint of ``LWRA`` and ``LWRB``.
- **shoulders**: ``LSHO`` moved 50 mm down the trunk axis (from the neck towards the root), the
  usual distance from the acromion marker to the gleno-humeral centre.
- **neck**: the midpoint of ``C7`` and ``CLAV``. **head**: the mean of the four head markers.

These are documented approximations without the subject's anthropometry; GPD features are
relative and tolerate a constant offset of a few centimetres.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from kinemetric.io.skeleton import CANONICAL_JOINTS

__all__ = [
    "MARKER_SETS",
    "MarkerSet",
    "closest_marker_set",
    "match_marker_set",
    "normalize_label",
]


Trajectories = Mapping[str, np.ndarray]


@dataclass(frozen=True)
class MarkerSet:
    """One way of computing the 15 canonical joints from labelled markers.

    Parameters
    ----------
    name : str
        Short identifier (``"plug-in-gait"``).
    required : dict of str to tuple of str
        Marker key -> accepted normalised labels. Every key must be found for the set to apply.
    optional : dict of str to tuple of str
        Markers used when present (medial knee, ankle and elbow markers).
    compute : callable
        ``compute(markers) -> dict`` from canonical joint name to an array of shape
        (n_frames, 3); ``markers`` maps the keys of ``required`` (and of the ``optional`` markers
        found) to trajectories of shape (n_frames, 3), in metres, in the file's axes.
    groups : dict of str to str
        Canonical joint name -> the marker group it comes from, for ``CanonicalMotion.mapping``.
    """

    name: str
    required: Mapping[str, tuple[str, ...]]
    compute: Callable[[Trajectories], dict[str, np.ndarray]]
    groups: Mapping[str, str]
    optional: Mapping[str, tuple[str, ...]] = field(default_factory=dict)


def normalize_label(label: str) -> str:
    """Return the comparable form of a C3D point label.

    Parameters
    ----------
    label : str
        A label as stored in ``POINT:LABELS``.

    Returns
    -------
    str
        The label after the last ``:`` (subject prefix dropped), upper-cased, letters and digits
        only.

    Examples
    --------
    >>> normalize_label("Subject01:l_asi ")
    'LASI'
    """
    return re.sub(r"[^0-9A-Z]", "", label.rsplit(":", 1)[-1].upper())


def match_marker_set(labels: list[str]) -> tuple[MarkerSet, dict[str, int]] | None:
    """Find the first marker set whose required markers are all labelled.

    Parameters
    ----------
    labels : list of str
        The file's point labels, in point order.

    Returns
    -------
    tuple of (MarkerSet, dict of str to int) or None
        The set and, for each of its required and found optional marker keys, the point index;
        ``None`` when no set applies.
    """
    index = _label_index(labels)
    for marker_set in MARKER_SETS:
        found = _find(marker_set.required, index)
        if len(found) == len(marker_set.required):
            found.update(_find(marker_set.optional, index))
            return marker_set, found
    return None


def closest_marker_set(labels: list[str]) -> tuple[MarkerSet, tuple[str, ...]]:
    """Return the marker set missing the fewest markers, and the markers it misses.

    Parameters
    ----------
    labels : list of str
        The file's point labels.

    Returns
    -------
    tuple of (MarkerSet, tuple of str)
        The closest set (ties go to the earlier set) and its missing marker keys, in order.
    """
    index = _label_index(labels)
    candidates = []
    for marker_set in MARKER_SETS:
        found = _find(marker_set.required, index)
        candidates.append((marker_set, tuple(k for k in marker_set.required if k not in found)))
    return min(candidates, key=lambda c: len(c[1]))  # min keeps the first of equals


def _label_index(labels: list[str]) -> dict[str, int]:
    index: dict[str, int] = {}
    for i, label in enumerate(labels):
        index.setdefault(normalize_label(label), i)  # the first of duplicated labels wins
    index.pop("", None)
    return index


def _find(wanted: Mapping[str, tuple[str, ...]], index: dict[str, int]) -> dict[str, int]:
    found = {}
    for key, aliases in wanted.items():
        for alias in aliases:
            if alias in index:
                found[key] = index[alias]
                break
    return found


# --------------------------------------------------------------------------------------------
# Geometry


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(norm > 1e-12, norm, 1.0)


def _harrington_hips(
    lasi: np.ndarray, rasi: np.ndarray, sacrum: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Hip joint centres from the ASIS markers and the mid-PSIS point (Harrington 2007)."""
    origin = 0.5 * (lasi + rasi)
    z = _unit(rasi - lasi)  # left -> right
    y = _unit(np.cross(z, origin - sacrum))  # superior
    x = np.cross(y, z)  # anterior
    width = np.linalg.norm(rasi - lasi, axis=-1, keepdims=True)
    depth = np.linalg.norm(origin - sacrum, axis=-1, keepdims=True)
    ap = -0.24 * depth - 0.0099
    vertical = -0.30 * width - 0.0109
    lateral = 0.33 * width + 0.0073
    base = origin + ap * x + vertical * y
    return base - lateral * z, base + lateral * z


_KNEE_OFFSET_M = 0.057
_ANKLE_OFFSET_M = 0.042
_ELBOW_OFFSET_M = 0.042
_SHOULDER_DROP_M = 0.050


def _hinge_centre(
    lateral: np.ndarray, proximal: np.ndarray, distal: np.ndarray, offset: float, side: str
) -> np.ndarray:
    """Centre E of a hinge from its lateral marker L, at ``offset`` along the flexion axis.

    Solves ``v·(L − S) = −d²``, ``v·(L − W) = −d²``, ``|v| = d`` for ``v = E − L`` per frame
    (``S`` proximal and ``W`` distal joint centres, arrays of shape (n_frames, 3)).
    """
    a, b = lateral - proximal, lateral - distal
    d2 = offset * offset
    aa, bb, ab = (np.einsum("ij,ij->i", x, y) for x, y in ((a, a), (b, b), (a, b)))
    det = aa * bb - ab * ab
    ok = det > 1e-12 * np.maximum(aa * bb, 1e-30)
    det = np.where(ok, det, 1.0)
    alpha = -d2 * (bb - ab) / det
    beta = -d2 * (aa - ab) / det
    v0 = alpha[:, None] * a + beta[:, None] * b  # the solution's part in the plane (S, L, W)
    c = np.cross(a, b)
    cc = np.einsum("ij,ij->i", c, c)
    gamma = np.sqrt(np.maximum(d2 - np.einsum("ij,ij->i", v0, v0), 0.0) / np.maximum(cc, 1e-30))
    sign = -1.0 if side == "L" else 1.0  # medial is along -(a x b) on the left, +(a x b) right
    centre = lateral + v0 + sign * gamma[:, None] * c
    # Degenerate frames (S, L and W in a line): step from L towards the S-W axis instead.
    axis = _unit(distal - proximal)
    rel = lateral - proximal
    towards = -(rel - np.einsum("ij,ij->i", rel, axis)[:, None] * axis)
    fallback = lateral + offset * _unit(towards)
    return np.where(ok[:, None], centre, fallback)


def _marker_joint_centres(m: Trajectories, pelvis: tuple[str, str, str, str | None]) -> dict:
    """Joint centres shared by every marker-based set; ``pelvis`` names the markers to use."""
    lasi_key, rasi_key, lpsi_key, rpsi_key = pelvis
    lasi, rasi = m[lasi_key], m[rasi_key]
    sacrum = m[lpsi_key] if rpsi_key is None else 0.5 * (m[lpsi_key] + m[rpsi_key])
    lhip, rhip = _harrington_hips(lasi, rasi, sacrum)
    pelvis_right = _unit(rasi - lasi)
    root = 0.5 * (lhip + rhip)
    neck = 0.5 * (m["C7"] + m["CLAV"])
    head = 0.25 * (m["LFHD"] + m["RFHD"] + m["LBHD"] + m["RBHD"])
    trunk_down = _unit(root - neck)

    def centre(lateral: str, medial: str, right_axis: np.ndarray, offset: float, side: str):
        if medial in m:
            return 0.5 * (m[lateral] + m[medial])
        inward = right_axis if side == "L" else -right_axis  # medial = towards the midline
        return m[lateral] + offset * inward

    out = {"root": root, "neck": neck, "head": head, "lhip": lhip, "rhip": rhip}
    for side in "LR":
        s = side.lower()
        out[f"{s}sho"] = m[f"{side}SHO"] + _SHOULDER_DROP_M * trunk_down
        out[f"{s}wri"] = 0.5 * (m[f"{side}WRA"] + m[f"{side}WRB"])
        if f"{side}ELBMED" in m:
            out[f"{s}elb"] = 0.5 * (m[f"{side}ELB"] + m[f"{side}ELBMED"])
        else:
            out[f"{s}elb"] = _hinge_centre(
                m[f"{side}ELB"], out[f"{s}sho"], out[f"{s}wri"], _ELBOW_OFFSET_M, side
            )
        out[f"{s}knee"] = centre(f"{side}KNE", f"{side}KNEMED", pelvis_right, _KNEE_OFFSET_M, side)
        out[f"{s}ank"] = centre(f"{side}ANK", f"{side}ANKMED", pelvis_right, _ANKLE_OFFSET_M, side)
    return out


def _same(*names: str) -> dict[str, tuple[str, ...]]:
    return {n: (n,) for n in names}


_COMMON = _same(
    "LFHD", "RFHD", "LBHD", "RBHD", "C7", "CLAV",
    "LSHO", "LELB", "LWRA", "LWRB", "RSHO", "RELB", "RWRA", "RWRB",
    "LKNE", "LANK", "RKNE", "RANK",
)  # fmt: skip
_MEDIAL = {
    "LKNEMED": ("LKNM", "LMKNE", "LKNEM", "LMFC", "LKNEMEDIAL"),
    "RKNEMED": ("RKNM", "RMKNE", "RKNEM", "RMFC", "RKNEMEDIAL"),
    "LANKMED": ("LMED", "LMMA", "LANKM", "LMMAL", "LANKMEDIAL"),
    "RANKMED": ("RMED", "RMMA", "RANKM", "RMMAL", "RANKMEDIAL"),
    "LELBMED": ("LELM", "LMEL", "LMEP", "LELBM", "LELBMEDIAL"),
    "RELBMED": ("RELM", "RMEL", "RMEP", "RELBM", "RELBMEDIAL"),
}
_LIMB_GROUPS = {
    "neck": "mid(C7, CLAV)",
    "head": "mean(LFHD, RFHD, LBHD, RBHD)",
    "lsho": "LSHO - 50 mm along the trunk",
    "rsho": "RSHO - 50 mm along the trunk",
    "lelb": "mid(LELB, medial) or LELB + 42 mm medial",
    "relb": "mid(RELB, medial) or RELB + 42 mm medial",
    "lwri": "mid(LWRA, LWRB)",
    "rwri": "mid(RWRA, RWRB)",
    "lknee": "mid(LKNE, medial) or LKNE + 57 mm medial",
    "rknee": "mid(RKNE, medial) or RKNE + 57 mm medial",
    "lank": "mid(LANK, medial) or LANK + 42 mm medial",
    "rank": "mid(RANK, medial) or RANK + 42 mm medial",
}


def _pelvis_groups(front: str, back: str) -> dict[str, str]:
    return {
        "root": f"mid(Harrington hip centres from {front}, {back})",
        "lhip": f"Harrington(L; {front}, {back})",
        "rhip": f"Harrington(R; {front}, {back})",
        **_LIMB_GROUPS,
    }


_CANONICAL_ALIASES: dict[str, tuple[str, ...]] = {
    "root": ("ROOT", "PELVIS", "HIPS", "MIDHIP", "HIPCENTER", "HIPCENTRE", "SPINEBASE"),
    "neck": ("NECK",),
    "head": ("HEAD",),
}
for _side, _word in (("L", "LEFT"), ("R", "RIGHT")):
    for _joint, _words in (
        ("sho", ("SHO", "SHOULDER")),
        ("elb", ("ELB", "ELBOW")),
        ("wri", ("WRI", "WRIST")),
        ("hip", ("HIP",)),
        ("knee", ("KNEE",)),
        ("ank", ("ANK", "ANKLE")),
    ):
        _full = _words[-1]
        _CANONICAL_ALIASES[_side.lower() + _joint] = (
            *(_side + w for w in _words),
            _word + _full,
            _full + _word,
            _full + _side,
        )


def _canonical_compute(m: Trajectories) -> dict[str, np.ndarray]:
    return {j: m[j] for j in CANONICAL_JOINTS}


_CANONICAL = MarkerSet(
    name="canonical",
    required={j: _CANONICAL_ALIASES[j] for j in CANONICAL_JOINTS},
    compute=_canonical_compute,
    groups={j: f"point {j}" for j in CANONICAL_JOINTS},
)
_PLUG_IN_GAIT = MarkerSet(
    name="plug-in-gait",
    required={**_same("LASI", "RASI", "LPSI", "RPSI"), **_COMMON},
    optional=_MEDIAL,
    compute=lambda m: _marker_joint_centres(m, ("LASI", "RASI", "LPSI", "RPSI")),
    groups=_pelvis_groups("LASI RASI", "LPSI RPSI"),
)
_PLUG_IN_GAIT_SACR = MarkerSet(
    name="plug-in-gait-sacr",
    required={**_same("LASI", "RASI", "SACR"), **_COMMON},
    optional=_MEDIAL,
    compute=lambda m: _marker_joint_centres(m, ("LASI", "RASI", "SACR", None)),
    groups=_pelvis_groups("LASI RASI", "SACR"),
)
_HDM05_CMU = MarkerSet(
    name="hdm05-cmu",
    required={**_same("LFWT", "RFWT", "LBWT", "RBWT"), **_COMMON},
    optional=_MEDIAL,
    compute=lambda m: _marker_joint_centres(m, ("LFWT", "RFWT", "LBWT", "RBWT")),
    groups=_pelvis_groups("LFWT RFWT", "LBWT RBWT"),
)

#: Marker sets in the order the C3D reader tries them.
MARKER_SETS: tuple[MarkerSet, ...] = (_CANONICAL, _PLUG_IN_GAIT, _PLUG_IN_GAIT_SACR, _HDM05_CMU)
