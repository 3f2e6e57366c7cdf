"""Procedural motions on a parametrised mocap-like skeleton, with BVH, ASF/AMC and joint exports.

Each motion *kind* (:data:`MOTION_KINDS`: walk, run, jump, squat, kick, wave, punch, bow,
raise_hand, turn) is a class of motion; an instance varies by body height and limb proportions,
tempo (``speed``), amplitude (``style``), smoothed angle noise, phase, heading, start position and,
for one-sided actions, the hand or foot used. Everything is drawn from ``numpy.random.Generator``
seeded by ``seed``, so a motion is a pure function of its arguments.

The skeleton (:data:`JOINT_NAMES`, 24 joints, Mixamo-style names) has a pelvis, three spine
joints, two neck joints, head, clavicles, shoulders, elbows, wrists, hand tips, hips, knees,
ankles and toes. Joint rotations are generated over time and turned into world positions by this
module's own forward kinematics (:attr:`SyntheticMotion.positions`: metres, Y-up, the body
facing +Z at rest with its left side on +X). The exports describe exactly the same motion:

- :meth:`SyntheticMotion.to_bvh`: one ``JOINT`` per skeleton joint, rotation channel order per
  joint (``ZXY`` by default, any order or a random order per joint), centimetres or metres;
- :meth:`SyntheticMotion.to_asf_amc`: CMU/HDM05 bone names (``root lhipjoint lfemur ltibia lfoot
  ltoes … lowerback upperback thorax lowerneck upperneck head lclavicle lhumerus lradius lwrist
  lhand …``), ``:units length`` (0.45 as HDM05 by default) and ``angle deg``, a per-bone ``axis``
  (zero, or random for tests);
- :meth:`SyntheticMotion.to_joint_array`: the project's NPZ/JSON joint arrays;
- :meth:`SyntheticMotion.marker_trajectories` and :meth:`SyntheticMotion.to_c3d`: markers of the
  Plug-in Gait or HDM05/CMU sets (:mod:`kinemetric.io.markersets`) rigidly attached to the
  segments, written as C3D.

Read back through :func:`kinemetric.io.load_motion` and mapped by
:func:`kinemetric.io.to_canonical`, the BVH and the ASF/AMC give
:meth:`SyntheticMotion.canonical_positions`: METHOD.md sec 1 maps ``Hips Neck Head LeftArm
LeftForeArm LeftHand LeftUpLeg LeftLeg LeftFoot`` and ``root lowerneck head lhumerus lradius
lwrist lfemur ltibia lfoot`` to the same points, because the clavicles start at the neck base
(``LeftShoulder`` shares the offset of ``Neck``) and the ASF bones are the BVH segments.

Examples
--------
>>> m = generate("walk", seed=1, n_frames=10)
>>> m.positions.shape
(10, 24, 3)
>>> m.canonical_positions().shape
(10, 15, 3)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from kinemetric.io.asfamc import write_asf_amc
from kinemetric.io.bvh import CHANNEL_ORDERS, write_bvh
from kinemetric.io.motion import Motion

__all__ = [
    "ASF_BONES",
    "CANONICAL_SOURCE_JOINTS",
    "JOINT_NAMES",
    "JOINT_PARENTS",
    "MOTION_KINDS",
    "SyntheticMotion",
    "SyntheticSkeleton",
    "generate",
    "generate_dataset",
    "make_skeleton",
]

MOTION_KINDS = (
    "walk", "run", "jump", "squat", "kick", "wave", "punch", "bow", "raise_hand", "turn",
)  # fmt: skip

#: Joints in depth-first order (parents first), Mixamo-style names.
JOINT_NAMES = (
    "Hips", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftHandIndex1",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightHandIndex1",
    "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
)  # fmt: skip
_J = {name: i for i, name in enumerate(JOINT_NAMES)}
JOINT_PARENTS = tuple(
    -1 if p is None else _J[p]  # only "Hips" has no parent
    for n, p in zip(
        JOINT_NAMES,
        (
            None,
            "Hips",
            "Spine",
            "Spine1",
            "Neck",
            "Neck1",
            "Spine1",
            "LeftShoulder",
            "LeftArm",
            "LeftForeArm",
            "LeftHand",
            "Spine1",
            "RightShoulder",
            "RightArm",
            "RightForeArm",
            "RightHand",
            "Hips",
            "LeftUpLeg",
            "LeftLeg",
            "LeftFoot",
            "Hips",
            "RightUpLeg",
            "RightLeg",
            "RightFoot",
        ),  # fmt: skip
        strict=True,
    )
)
#: Joints with an End Site (leaves).
_LEAVES = ("Head", "LeftHandIndex1", "RightHandIndex1", "LeftToeBase", "RightToeBase")

#: Canonical joint -> the skeleton joint at the same point (METHOD.md sec 1, BVH column).
CANONICAL_SOURCE_JOINTS = {
    "root": "Hips", "neck": "Neck", "head": "Head",
    "lsho": "LeftArm", "lelb": "LeftForeArm", "lwri": "LeftHand",
    "rsho": "RightArm", "relb": "RightForeArm", "rwri": "RightHand",
    "lhip": "LeftUpLeg", "lknee": "LeftLeg", "lank": "LeftFoot",
    "rhip": "RightUpLeg", "rknee": "RightLeg", "rank": "RightFoot",
}  # fmt: skip

#: ASF bones: name -> (segment end: a joint or "<joint>.end" for an End Site, parent bone).
#: The bone is the segment from the end joint's parent to the end joint; its rotation is the
#: local rotation of its start joint, except for the root's children (the root carries it).
ASF_BONES = {
    "lhipjoint": ("LeftUpLeg", "root"),
    "lfemur": ("LeftLeg", "lhipjoint"),
    "ltibia": ("LeftFoot", "lfemur"),
    "lfoot": ("LeftToeBase", "ltibia"),
    "ltoes": ("LeftToeBase.end", "lfoot"),
    "rhipjoint": ("RightUpLeg", "root"),
    "rfemur": ("RightLeg", "rhipjoint"),
    "rtibia": ("RightFoot", "rfemur"),
    "rfoot": ("RightToeBase", "rtibia"),
    "rtoes": ("RightToeBase.end", "rfoot"),
    "lowerback": ("Spine", "root"),
    "upperback": ("Spine1", "lowerback"),
    "thorax": ("Neck", "upperback"),
    "lowerneck": ("Neck1", "thorax"),
    "upperneck": ("Head", "lowerneck"),
    "head": ("Head.end", "upperneck"),
    "lclavicle": ("LeftArm", "thorax"),
    "lhumerus": ("LeftForeArm", "lclavicle"),
    "lradius": ("LeftHand", "lhumerus"),
    "lwrist": ("LeftHandIndex1", "lradius"),
    "lhand": ("LeftHandIndex1.end", "lwrist"),
    "rclavicle": ("RightArm", "thorax"),
    "rhumerus": ("RightForeArm", "rclavicle"),
    "rradius": ("RightHand", "rhumerus"),
    "rwrist": ("RightHandIndex1", "rradius"),
    "rhand": ("RightHandIndex1.end", "rwrist"),
}

_DEG = np.pi / 180.0
_ANKLE_HEIGHT = 0.039  # ankle centre above the sole, fraction of body height
_DURATION_S = {
    "walk": 4.0, "run": 3.0, "jump": 3.5, "squat": 4.0, "kick": 3.2,
    "wave": 3.0, "punch": 3.0, "bow": 4.0, "raise_hand": 4.0, "turn": 4.0,
}  # fmt: skip


# --------------------------------------------------------------------------------------------
# Skeleton


@dataclass(frozen=True, eq=False)
class SyntheticSkeleton:
    """A rest skeleton: joint offsets from the parent, world-aligned, metres, Y-up.

    Parameters
    ----------
    offsets : ndarray of shape (n_joints, 3)
        Offset of each joint from its parent at rest (the root's is its rest position).
    end_sites : ndarray of shape (n_leaves, 3)
        End Site offsets of the leaf joints, in the order of ``_LEAVES``.
    body_height_m : float
        Standing height (ground to the top of the head) in metres.
    proportions : dict of str to float
        Scale factors of the torso, arms, legs and shoulder width relative to the average.
    """

    offsets: np.ndarray
    end_sites: np.ndarray
    body_height_m: float
    proportions: dict[str, float] = field(default_factory=dict)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Names of the joints (:data:`JOINT_NAMES`)."""
        return JOINT_NAMES

    @property
    def parents(self) -> tuple[int, ...]:
        """Parent index of each joint, ``-1`` for the root."""
        return JOINT_PARENTS

    def end_site(self, joint: str) -> np.ndarray:
        """End Site offset of a leaf joint, shape (3,), metres."""
        return self.end_sites[_LEAVES.index(joint)]


def make_skeleton(
    body_height_m: float = 1.75, proportions: dict[str, float] | None = None
) -> SyntheticSkeleton:
    """Build the rest skeleton of a person of the given height and proportions.

    Parameters
    ----------
    body_height_m : float, default 1.75
        Standing height in metres, between 0.5 and 2.5.
    proportions : dict of str to float, optional
        Multipliers (around 1) for ``"torso"``, ``"arms"``, ``"legs"`` and ``"shoulders"``.

    Returns
    -------
    SyntheticSkeleton
        Arms hang down at rest, feet flat on the ground (y = 0), facing +Z, left on +X.
    """
    if not 0.5 <= body_height_m <= 2.5:
        raise ValueError(f"body_height_m={body_height_m} is outside [0.5, 2.5]")
    p = {"torso": 1.0, "arms": 1.0, "legs": 1.0, "shoulders": 1.0}
    if proportions:
        unknown = set(proportions) - set(p)
        if unknown:
            raise ValueError(f"unknown proportions {sorted(unknown)}; expected {sorted(p)}")
        p.update(proportions)
    for key, value in p.items():
        if not 0.5 <= value <= 1.5:
            raise ValueError(f"proportions[{key!r}]={value} is outside [0.5, 1.5]")
    # Segment lengths as fractions of height (anthropometric averages), then scaled.
    thigh, shank, ankle_h = 0.245 * p["legs"], 0.235 * p["legs"], _ANKLE_HEIGHT
    spine = np.array([0.060, 0.100, 0.130]) * p["torso"]
    neck, head = 0.036, 0.036
    upper_arm, forearm, hand = 0.186 * p["arms"], 0.146 * p["arms"], 0.050 * p["arms"]
    shoulder_x = 0.105 * p["shoulders"]
    hip_x, hip_drop = 0.052, 0.030
    head_top = 0.089  # skull base to the top of the head
    # The fractions above sum to about 1; rescale so that the standing height is exact.
    total = ankle_h + shank + thigh + hip_drop + spine.sum() + neck + head + head_top
    hips_y = ankle_h + shank + thigh + hip_drop
    o = {
        "Hips": (0.0, hips_y, 0.0),
        "Spine": (0.0, spine[0], -0.006),
        "Spine1": (0.0, spine[1], -0.004),
        "Neck": (0.0, spine[2], 0.004),
        "Neck1": (0.0, neck, 0.006),
        "Head": (0.0, head, 0.008),
        "LeftShoulder": (0.0, spine[2], 0.004),  # the clavicle starts at the neck base
        "LeftArm": (shoulder_x, -0.020, -0.006),
        "LeftForeArm": (0.004, -upper_arm, -0.004),
        "LeftHand": (0.002, -forearm, 0.008),
        "LeftHandIndex1": (0.0, -hand, 0.006),
        "LeftUpLeg": (hip_x, -hip_drop, 0.004),
        "LeftLeg": (0.004, -thigh, 0.006),
        "LeftFoot": (0.0, -shank, -0.012),
        "LeftToeBase": (0.0, -ankle_h, 0.080),
    }
    for name in list(o):
        if name.startswith("Left"):
            x, y, z = o[name]
            o["Right" + name[4:]] = (-x, y, z)
    h = body_height_m / total
    offsets = np.array([o[n] for n in JOINT_NAMES], dtype=np.float64) * h
    ends = {
        "Head": (0.0, head_top, 0.012),
        "LeftHandIndex1": (0.0, -0.040, 0.004),
        "RightHandIndex1": (0.0, -0.040, 0.004),
        "LeftToeBase": (0.0, 0.0, 0.045),
        "RightToeBase": (0.0, 0.0, 0.045),
    }
    end_sites = np.array([ends[n] for n in _LEAVES], dtype=np.float64) * h
    return SyntheticSkeleton(offsets, end_sites, float(body_height_m), dict(p))


# --------------------------------------------------------------------------------------------
# Rotations and forward kinematics


def _axis_matrices(axis: str, angle_rad: np.ndarray) -> np.ndarray:
    """Rotation matrices of shape (n, 3, 3) about a coordinate axis."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    one, zero = np.ones_like(c), np.zeros_like(c)
    rows = {
        "x": ((one, zero, zero), (zero, c, -s), (zero, s, c)),
        "y": ((c, zero, s), (zero, one, zero), (-s, zero, c)),
        "z": ((c, -s, zero), (s, c, zero), (zero, zero, one)),
    }[axis]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def _forward_kinematics(
    offsets: np.ndarray, rotations: np.ndarray, root_position: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World positions (n_frames, n_joints, 3) and orientations (n_frames, n_joints, 3, 3)."""
    n_frames, n_joints = rotations.shape[:2]
    world_rot = np.empty_like(rotations)
    world_pos = np.empty((n_frames, n_joints, 3))
    for j, parent in enumerate(JOINT_PARENTS):
        if parent < 0:
            world_rot[:, j] = rotations[:, j]
            world_pos[:, j] = root_position
        else:
            world_rot[:, j] = world_rot[:, parent] @ rotations[:, j]
            world_pos[:, j] = world_pos[:, parent] + world_rot[:, parent] @ offsets[j]
    return world_pos, world_rot


# --------------------------------------------------------------------------------------------
# The motion value object


@dataclass(frozen=True, eq=False)
class SyntheticMotion:
    """A generated motion: rest skeleton, local joint rotations and root trajectory.

    Parameters
    ----------
    kind : str
        One of :data:`MOTION_KINDS`.
    skeleton : SyntheticSkeleton
        The rest skeleton.
    rotations : ndarray of shape (n_frames, n_joints, 3, 3)
        Local rotation of each joint relative to its parent (the root's is its world
        orientation); a joint's rotation turns the offsets of its children.
    root_position : ndarray of shape (n_frames, 3)
        World position of the root (``Hips``) in metres, Y-up.
    fps : float
        Frames per second.
    params : dict
        The parameters the motion was generated with (seed, height, speed, style, noise,
        side, phase, heading…), for labels and reports.
    """

    kind: str
    skeleton: SyntheticSkeleton
    rotations: np.ndarray
    root_position: np.ndarray
    fps: float
    params: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        """Number of frames."""
        return int(self.rotations.shape[0])

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names (:data:`JOINT_NAMES`)."""
        return JOINT_NAMES

    @property
    def parents(self) -> tuple[int, ...]:
        """Parent index per joint."""
        return JOINT_PARENTS

    @cached_property
    def _fk(self) -> tuple[np.ndarray, np.ndarray]:
        return _forward_kinematics(self.skeleton.offsets, self.rotations, self.root_position)

    @property
    def positions(self) -> np.ndarray:
        """World joint positions, ndarray of shape (n_frames, n_joints, 3), metres, Y-up."""
        return self._fk[0]

    def canonical_positions(self) -> np.ndarray:
        """Ground truth of the 15 canonical joints, shape (n_frames, 15, 3), metres, Y-up.

        Returns
        -------
        ndarray of shape (n_frames, 15, 3)
            Positions of :data:`CANONICAL_SOURCE_JOINTS` in canonical order.
        """
        columns = [_J[name] for name in CANONICAL_SOURCE_JOINTS.values()]
        return self.positions[:, columns]

    def end_site_positions(self) -> np.ndarray:
        """World positions of the five End Sites, shape (n_frames, 5, 3), metres."""
        pos, rot = self._fk
        return np.stack(
            [pos[:, _J[j]] + rot[:, _J[j]] @ self.skeleton.end_site(j) for j in _LEAVES], axis=1
        )

    def to_motion(self) -> Motion:
        """Return the ground truth as a :class:`~kinemetric.io.motion.Motion` (``"joints"``).

        Returns
        -------
        Motion
            The 24 joints' world positions, metres, Y-up.
        """
        return Motion(
            positions=self.positions.copy(),
            joint_names=JOINT_NAMES,
            parents=JOINT_PARENTS,
            fps=float(self.fps),
            format="joints",
            diagnostics=(f"synthetic {self.kind}, seed {self.params.get('seed')}",),
            name=f"synthetic_{self.kind}_{self.params.get('seed')}",
        )

    def to_joint_array(self, encoding: str = "npz") -> bytes:
        """Encode the ground truth as the project's joint-array format.

        Parameters
        ----------
        encoding : {"npz", "json"}
            Which encoding of :mod:`kinemetric.io.joints`.

        Returns
        -------
        bytes
            The file, readable by :func:`kinemetric.io.joints.read_joint_array`.
        """
        from kinemetric.io.joints import write_joint_array_json, write_joint_array_npz

        if encoding == "npz":
            return write_joint_array_npz(self.to_motion())
        if encoding == "json":
            return write_joint_array_json(self.to_motion())
        raise ValueError(f"encoding={encoding!r}: expected 'npz' or 'json'")

    # ----------------------------------------------------------------------------------------
    # BVH

    def to_bvh(
        self,
        *,
        units: str = "cm",
        channel_order: str | dict[str, str] = "ZXY",
        seed: int | None = None,
    ) -> str:
        """Write the motion as BVH text.

        Parameters
        ----------
        units : {"cm", "m"}
            Length unit of offsets and root positions.
        channel_order : str or dict of str to str, default "ZXY"
            Rotation channel order for every joint (``"ZXY"``), per joint (a dict; joints not
            listed use ``ZXY``), or ``"random"`` for a random order per joint drawn from ``seed``.
        seed : int, optional
            Seed of the random orders.

        Returns
        -------
        str
            A BVH file; angles in degrees, ``Frame Time`` = 1 / fps.
        """
        return write_bvh(
            JOINT_NAMES,
            JOINT_PARENTS,
            self.skeleton.offsets,
            self.rotations,
            self.root_position,
            self.fps,
            channel_orders=_channel_orders(channel_order, seed),
            end_sites={name: self.skeleton.end_site(name) for name in _LEAVES},
            units=units,
        )

    # ----------------------------------------------------------------------------------------
    # ASF/AMC

    def to_asf_amc(
        self, *, length_unit: float = 0.45, random_axes: bool = False, seed: int | None = None
    ) -> tuple[str, str]:
        """Write the motion as a CMU/HDM05-style ASF skeleton and AMC motion.

        Parameters
        ----------
        length_unit : float, default 0.45
            The ``:units length`` value: file lengths are inches times it (HDM05 uses 0.45,
            so metres = value / 0.45 * 0.0254).
        random_axes : bool, default False
            Give every bone a random ``axis`` (its local frame), to exercise readers; otherwise
            all axes are zero.
        seed : int, optional
            Seed of the random axes.

        Returns
        -------
        asf_text, amc_text : str
            ``:units angle deg``; AMC ``:FULLY-SPECIFIED`` and ``:DEGREES``, frames from 1.
        """
        rng = np.random.default_rng(seed)
        axes = {
            b: (rng.uniform(-np.pi, np.pi, size=3) if random_axes else np.zeros(3))
            for b in ASF_BONES
        }
        bones, rotating = {}, {}
        for bone, (end, parent_bone) in ASF_BONES.items():
            vector, start_joint = self._segment(end)
            bones[bone] = (parent_bone, vector)
            if parent_bone != "root":  # the root carries its children
                rotating[bone] = self.rotations[:, start_joint]
        return write_asf_amc(
            bones,
            self.root_position,
            self.rotations[:, 0],
            rotating,
            axes_rad=axes,
            length_unit=length_unit,
            name=f"synthetic_{self.kind}",
            documentation=f"kinemetric synthetic motion {self.kind}, params {self.params}",
            comment="ASF written by kinemetric.synth",
            asf_reference="synthetic",
        )

    # ----------------------------------------------------------------------------------------
    # Markers and C3D

    def marker_trajectories(self, marker_set: str = "plug-in-gait") -> dict[str, np.ndarray]:
        """Markers rigidly attached to the segments, as a motion-capture system would see them.

        Parameters
        ----------
        marker_set : {"plug-in-gait", "plug-in-gait-sacr", "hdm05-cmu", "canonical"}
            Which labels and pelvis markers to produce; ``"canonical"`` gives one point per
            canonical joint, labelled with its canonical name, at the skeleton joint.

        Returns
        -------
        dict of str to ndarray of shape (n_frames, 3)
            Marker label -> world position in metres, Y-up.

        Notes
        -----
        The markers are placed so that the joint-centre rules of :mod:`kinemetric.io.markersets`
        invert exactly for the hips (Harrington, with a pelvis depth of 0.16 m), wrists, neck
        and head, and up to the limb's rotation for knees, ankles, elbows (42-57 mm lateral of
        the joint in the proximal segment's frame) and shoulders (50 mm above, in the clavicle's
        frame). The C3D root is the midpoint of the hip centres, not ``Hips``.
        """
        pos, rot = self._fk
        if marker_set == "canonical":
            return {c: pos[:, _J[j]].copy() for c, j in CANONICAL_SOURCE_JOINTS.items()}
        pelvis_names = {
            "plug-in-gait": ("LASI", "RASI", "LPSI", "RPSI"),
            "plug-in-gait-sacr": ("LASI", "RASI", "LPSI", "RPSI"),
            "hdm05-cmu": ("LFWT", "RFWT", "LBWT", "RBWT"),
        }.get(marker_set)
        if pelvis_names is None:
            raise ValueError(
                f"marker_set={marker_set!r}: expected 'plug-in-gait', 'plug-in-gait-sacr', "
                "'hdm05-cmu' or 'canonical'"
            )

        def attach(joint: str, frame_joint: str, offset) -> np.ndarray:
            return pos[:, _J[joint]] + rot[:, _J[frame_joint]] @ np.asarray(offset, dtype=float)

        hip = self.skeleton.offsets[_J["LeftUpLeg"]]  # left hip centre in the Hips frame
        lateral = hip[0]
        width = (lateral - 0.0073) / 0.33  # Harrington's z = 0.33 PW + 7.3 mm, inverted
        depth = 0.16
        ap, vertical = -0.24 * depth - 0.0099, -0.30 * width - 0.0109
        origin = hip - np.array([lateral, vertical, ap])  # mid-ASIS in the Hips frame
        ex, ez = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
        pelvis = (
            origin + 0.5 * width * ex,
            origin - 0.5 * width * ex,
            origin - depth * ez + 0.045 * ex,
            origin - depth * ez - 0.045 * ex,
        )
        markers = {n: attach("Hips", "Hips", p) for n, p in zip(pelvis_names, pelvis, strict=True)}
        if marker_set == "plug-in-gait-sacr":
            markers["SACR"] = 0.5 * (markers.pop("LPSI") + markers.pop("RPSI"))
        for side, sign in (("L", 1.0), ("R", -1.0)):
            s = "Left" if side == "L" else "Right"
            markers[f"{side}KNE"] = attach(f"{s}Leg", f"{s}UpLeg", (sign * 0.057, 0, 0))
            markers[f"{side}ANK"] = attach(f"{s}Foot", f"{s}Leg", (sign * 0.042, 0, 0))
            markers[f"{side}ELB"] = attach(f"{s}ForeArm", f"{s}Arm", (sign * 0.042, 0, 0))
            markers[f"{side}WRA"] = attach(f"{s}Hand", f"{s}ForeArm", (0, 0, 0.02))
            markers[f"{side}WRB"] = attach(f"{s}Hand", f"{s}ForeArm", (0, 0, -0.02))
            markers[f"{side}SHO"] = attach(f"{s}Arm", f"{s}Shoulder", (0, 0.05, 0))
            markers[f"{side}FHD"] = attach("Head", "Head", (sign * 0.07, 0.0, 0.09))
            markers[f"{side}BHD"] = attach("Head", "Head", (sign * 0.07, 0.0, -0.09))
            markers[f"{side}TOE"] = attach(f"{s}ToeBase", f"{s}ToeBase", (0, 0, 0.03))
            markers[f"{side}HEE"] = attach(f"{s}Foot", f"{s}Foot", (0, -0.03, -0.05))
            markers[f"{side}FIN"] = attach(f"{s}HandIndex1", f"{s}HandIndex1", (0, -0.03, 0))
        markers["C7"] = attach("Neck", "Spine1", (0, 0, -0.08))
        markers["CLAV"] = attach("Neck", "Spine1", (0, 0, 0.08))
        markers["T10"] = attach("Spine1", "Spine", (0, 0, -0.12))
        markers["STRN"] = attach("Spine1", "Spine", (0, 0, 0.12))
        return markers

    def to_c3d(
        self,
        *,
        marker_set: str = "plug-in-gait",
        units: str = "mm",
        up_axis: str = "z",
        subject: str | None = None,
    ) -> bytes:
        """Write :meth:`marker_trajectories` as a C3D file.

        Parameters
        ----------
        marker_set : str, default "plug-in-gait"
            See :meth:`marker_trajectories`.
        units : {"mm", "cm", "m"}, default "mm"
            ``POINT:UNITS`` of the stored coordinates.
        up_axis : {"z", "y"}, default "z"
            Store Z-up (as most C3D files are) or Y-up.
        subject : str, optional
            Prefix every label with ``"<subject>:"``, as Vicon Nexus does.

        Returns
        -------
        bytes
            A C3D file that :func:`kinemetric.io.c3d.read_c3d` reads back.
        """
        from kinemetric.io.c3d import write_c3d

        markers = self.marker_trajectories(marker_set)
        if subject:
            markers = {f"{subject}:{k}": v for k, v in markers.items()}
        return write_c3d(markers, fps=self.fps, units=units, up_axis=up_axis)

    def _segment(self, end: str) -> tuple[np.ndarray, int]:
        """Rest vector (metres) of the segment ending at ``end``, and its start joint index."""
        if end.endswith(".end"):
            joint = end[: -len(".end")]
            return self.skeleton.end_site(joint), _J[joint]
        j = _J[end]
        return self.skeleton.offsets[j], JOINT_PARENTS[j]


def _channel_orders(channel_order: str | dict[str, str], seed: int | None) -> dict[str, str]:
    if isinstance(channel_order, dict):
        unknown = set(channel_order) - set(JOINT_NAMES)
        if unknown:
            raise ValueError(f"channel_order names unknown joints {sorted(unknown)}")
        orders = {n: channel_order.get(n, "ZXY").upper() for n in JOINT_NAMES}
    elif channel_order == "random":
        rng = np.random.default_rng(seed)
        orders = {n: CHANNEL_ORDERS[int(rng.integers(len(CHANNEL_ORDERS)))] for n in JOINT_NAMES}
    else:
        orders = {n: str(channel_order).upper() for n in JOINT_NAMES}
    for name, order in orders.items():
        if order not in CHANNEL_ORDERS:
            raise ValueError(f"channel order {order!r} of {name}: expected one of {CHANNEL_ORDERS}")
    return orders


# --------------------------------------------------------------------------------------------
# Motion programs: anatomical angles (radians) per channel over time


class _Pose:
    """Anatomical joint angles over time, turned into local rotation matrices.

    Channels are ``(joint, kind)`` with kind ``flex`` (forward flexion; knee: bending),
    ``abd`` (abduction, away from the midline), ``twist`` (about the vertical, to the left).
    Signs are converted per joint, mirrored for the right side.
    """

    _FLEX_SIGN = {
        "UpLeg": -1.0, "Leg": 1.0, "Foot": -1.0, "ToeBase": -1.0, "Arm": -1.0, "ForeArm": -1.0,
        "Hand": -1.0, "Shoulder": -1.0, "Spine": 1.0, "Spine1": 1.0, "Neck": 1.0, "Neck1": 1.0,
        "Head": 1.0, "Hips": 1.0,
    }  # fmt: skip

    def __init__(self, n_frames: int) -> None:
        self.n = n_frames
        self.angles: dict[tuple[str, str], np.ndarray] = {}

    def add(self, joint: str, kind: str, angle_rad: np.ndarray | float) -> None:
        key = (joint, kind)
        value = np.broadcast_to(np.asarray(angle_rad, dtype=np.float64), (self.n,))
        self.angles[key] = self.angles.get(key, np.zeros(self.n)) + value

    def matrices(self) -> np.ndarray:
        """Local rotations (n_frames, n_joints, 3, 3): ``R = Ry(twist) @ Rz(abd) @ Rx(flex)``."""
        out = np.broadcast_to(np.eye(3), (self.n, len(JOINT_NAMES), 3, 3)).copy()
        for j, name in enumerate(JOINT_NAMES):
            side = -1.0 if name.startswith("Right") else 1.0
            base = name.removeprefix("Left").removeprefix("Right")
            zero = np.zeros(self.n)
            flex = self.angles.get((name, "flex"), zero) * self._FLEX_SIGN.get(base, 1.0)
            abd = self.angles.get((name, "abd"), zero) * side
            twist = self.angles.get((name, "twist"), zero) * side
            if not (flex.any() or abd.any() or twist.any()):
                continue
            out[:, j] = (
                _axis_matrices("y", twist) @ _axis_matrices("z", abd) @ _axis_matrices("x", flex)
            )
        return out


def _keyed(u: np.ndarray, keys: Sequence[tuple[float, float]]) -> np.ndarray:
    """Smooth periodic curve through ``(cycle fraction, degrees)`` keys; radians at ``u``."""
    times = np.array([k[0] for k in keys])
    values = np.array([k[1] for k in keys]) * _DEG
    tiled_t = np.concatenate([times - 1.0, times, times + 1.0])
    tiled_v = np.tile(values, 3)
    _, unique = np.unique(tiled_t, return_index=True)
    curve = PchipInterpolator(tiled_t[unique], tiled_v[unique])
    return curve(np.mod(u, 1.0))


@dataclass
class _Program:
    t: np.ndarray  # (n_frames,) seconds
    speed: float
    amp: float  # amplitude multiplier from style
    phase: float  # radians
    side: str  # "Left" or "Right": the active hand / foot
    height: float

    @property
    def other(self) -> str:
        return "Right" if self.side == "Left" else "Left"

    def cycle(self, period_s: float) -> np.ndarray:
        """Cycle fraction at each frame for a motion of the given period at this speed."""
        return self.t * self.speed / period_s + self.phase / (2 * np.pi)


def _gait(pose: _Pose, c: np.ndarray, a: float, run: bool) -> None:
    hip, knee, arm, elbow = (38, 75, 34, 85) if run else (22, 42, 16, 16)
    for side, shift in (("Left", 0.0), ("Right", np.pi)):
        ph = c + shift
        pose.add(f"{side}UpLeg", "flex", hip * a * _DEG * np.sin(ph) + (10 if run else 0) * _DEG)
        bend = np.maximum(0.0, np.sin(ph + np.pi / 2)) ** 2
        pose.add(f"{side}Leg", "flex", (6 + knee * a * bend) * _DEG)
        pose.add(f"{side}Foot", "flex", 10 * a * _DEG * np.sin(ph - 0.6))
        pose.add(f"{side}Arm", "flex", arm * a * _DEG * np.sin(ph + np.pi))
        pose.add(f"{side}Arm", "abd", 6 * _DEG)
        pose.add(f"{side}ForeArm", "flex", (elbow + 10 * a * np.sin(ph + np.pi)) * _DEG)
    pose.add("Spine1", "twist", 6 * a * _DEG * np.sin(c))
    pose.add("Hips", "twist", -4 * a * _DEG * np.sin(c))
    pose.add("Spine", "flex", (9 if run else 2) * _DEG)


def _locomotion(prog: _Program, pose: _Pose, run: bool) -> tuple[np.ndarray, np.ndarray]:
    """Walk or run forward: the gait cycle, and a flight phase when running."""
    a, h = prog.amp, prog.height
    freq = (1.45 if run else 0.9) * prog.speed
    c = 2 * np.pi * freq * prog.t + prog.phase
    _gait(pose, c, a, run)
    velocity = (3.0 if run else 1.3) * prog.speed * h / 1.75
    travel = velocity * prog.t
    lift = np.zeros(len(prog.t))
    if run:
        lift = 0.05 * a * h / 1.75 * np.maximum(0.0, np.sin(2 * c)) ** 2
    return travel, lift


def _walk(prog: _Program, pose: _Pose) -> tuple[np.ndarray, np.ndarray]:
    """Walk forward at 1.3 m/s times ``speed`` (for a 1.75 m body)."""
    return _locomotion(prog, pose, run=False)


def _run(prog: _Program, pose: _Pose) -> tuple[np.ndarray, np.ndarray]:
    """Run forward at 3 m/s times ``speed`` (for a 1.75 m body)."""
    return _locomotion(prog, pose, run=True)


def _in_place(prog: _Program) -> tuple[np.ndarray, np.ndarray]:
    """No forward travel and no lift: a motion on the spot."""
    n = len(prog.t)
    return np.zeros(n), np.zeros(n)


def _jump(prog: _Program, pose: _Pose) -> tuple[np.ndarray, np.ndarray]:
    """Jump: crouch, take off with the arms swung up, fly and land (a 1.4 s cycle)."""
    a, h = prog.amp, prog.height
    u = prog.cycle(1.4)
    pose.add(
        "LeftLeg",
        "flex",
        _keyed(
            u,
            [
                (0, 5),
                (0.25, 70 * a),
                (0.38, 8),
                (0.45, 15),
                (0.72, 25),
                (0.82, 55 * a),
                (0.92, 12),
            ],
        ),
    )
    pose.add(
        "LeftUpLeg",
        "flex",
        _keyed(
            u,
            [
                (0, 5),
                (0.25, 55 * a),
                (0.38, 0),
                (0.45, 12),
                (0.72, 20),
                (0.82, 45 * a),
                (0.92, 8),
            ],
        ),
    )
    pose.add(
        "LeftFoot",
        "flex",
        _keyed(u, [(0, 0), (0.25, 22), (0.38, -35), (0.6, -15), (0.82, 20), (0.92, 4)]),
    )
    for part in ("Leg", "UpLeg", "Foot"):  # both legs alike
        pose.add(f"Right{part}", "flex", pose.angles[(f"Left{part}", "flex")])
    pose.add("Spine", "flex", _keyed(u, [(0, 0), (0.25, 25 * a), (0.4, -4), (0.82, 20), (0.92, 4)]))
    arms = _keyed(
        u,
        [
            (0, 0),
            (0.25, -45 * a),
            (0.4, 120),
            (0.55, 165 * a),
            (0.75, 140),
            (0.85, 25),
            (0.95, 0),
        ],
    )
    for side in ("Left", "Right"):
        pose.add(f"{side}Arm", "flex", arms)
        pose.add(f"{side}ForeArm", "flex", 12 * _DEG)
    frac = np.mod(u, 1.0)
    flight = (frac > 0.42) & (frac < 0.76)
    lift = np.where(flight, 0.28 * a * h / 1.75 * np.sin(np.pi * (frac - 0.42) / 0.34), 0.0)
    return np.zeros(len(prog.t)), lift


def _squat(prog: _Program, pose: _Pose) -> tuple[np.ndarray, np.ndarray]:
    """Squat: knees and hips bend down and back up, arms forward (a 2.6 s cycle)."""
    a = prog.amp
    u = prog.cycle(2.6)
    down = _keyed(u, [(0, 0), (0.1, 0), (0.45, 1), (0.55, 1), (0.9, 0)]) / _DEG
    for side in ("Left", "Right"):
        pose.add(f"{side}Leg", "flex", (5 + 115 * a * down) * _DEG)
        pose.add(f"{side}UpLeg", "flex", (5 + 85 * a * down) * _DEG)
        pose.add(f"{side}Foot", "flex", 28 * a * down * _DEG)
        pose.add(f"{side}Arm", "flex", 85 * down * _DEG)
    pose.add("Spine", "flex", 18 * a * down * _DEG)
    pose.add("Hips", "flex", 15 * a * down * _DEG)
    for side in ("Left", "Right"):  # the thighs follow the pelvis tilt back to forward
        pose.add(f"{side}UpLeg", "flex", 15 * a * down * _DEG)
    return _in_place(prog)


def _kick(prog: _Program, pose: _Pose) -> tuple[np.ndarray, np.ndarray]:
    """Kick: the active leg swings forward and the knee snaps straight (a 1.6 s cycle)."""
    a, s, o = prog.amp, prog.side, prog.other
    u = prog.cycle(1.6)
    pose.add(
        f"{s}UpLeg",
        "flex",
        _keyed(u, [(0, 0), (0.2, -15), (0.4, 60 * a), (0.5, 85 * a), (0.6, 50), (0.8, 0)]),
    )
    pose.add(
        f"{s}Leg",
        "flex",
        _keyed(u, [(0, 5), (0.2, 60), (0.4, 90), (0.5, 4), (0.6, 40), (0.8, 5)]),
    )
    pose.add(f"{s}Foot", "flex", _keyed(u, [(0, 0), (0.4, -10), (0.5, -30), (0.7, 0)]))
    pose.add(f"{o}Leg", "flex", _keyed(u, [(0, 8), (0.4, 20), (0.6, 15), (0.9, 8)]))
    pose.add(f"{o}UpLeg", "flex", _keyed(u, [(0, 5), (0.4, 12), (0.6, 10), (0.9, 5)]))
    pose.add("Spine", "flex", _keyed(u, [(0, 0), (0.4, -10), (0.5, -15 * a), (0.7, -4)]))
    pose.add(f"{o}Arm", "flex", _keyed(u, [(0, 10), (0.5, 45), (0.8, 10)]))
    pose.add(f"{s}Arm", "abd", _keyed(u, [(0, 10), (0.5, 40 * a), (0.8, 10)]))
    pose.add(f"{o}ForeArm", "flex", 35 * _DEG)
    pose.add(f"{s}ForeArm", "flex", 25 * _DEG)
    return _in_place(prog)


def _wave(prog: _Program, pose: _Pose) -> tuple[np.ndarray, np.ndarray]:
    """Wave: the active arm goes up and the forearm waves, head turned to it (3 s)."""
    a, s, o = prog.amp, prog.side, prog.other
    u = prog.cycle(3.0)
    up = _keyed(u, [(0, 0), (0.15, 1), (0.85, 1), (0.97, 0)]) / _DEG
    pose.add(f"{s}Arm", "abd", (150 * a * up) * _DEG)
    pose.add(f"{s}Arm", "flex", 15 * up * _DEG)
    pose.add(f"{s}ForeArm", "flex", (20 + 25 * up) * _DEG)
    wave = 28 * a * np.sin(2 * np.pi * 2.2 * prog.speed * prog.t + prog.phase)
    pose.add(f"{s}ForeArm", "abd", wave * up * _DEG)
    pose.add(f"{s}Hand", "abd", 0.5 * wave * up * _DEG)
    pose.add("Neck", "twist", (12 if s == "Left" else -12) * up * _DEG)
    pose.add(f"{o}Arm", "abd", 5 * _DEG)
    return _in_place(prog)


def _punch(prog: _Program, pose: _Pose) -> tuple[np.ndarray, np.ndarray]:
    """Punch: from a guard the active arm strikes forward, the torso turning (0.9 s)."""
    a, s = prog.amp, prog.side
    u = prog.cycle(0.9)
    for side in ("Left", "Right"):
        pose.add(f"{side}Arm", "flex", 40 * _DEG)
        pose.add(f"{side}Arm", "abd", 12 * _DEG)
        pose.add(f"{side}ForeArm", "flex", 115 * _DEG)
    strike = _keyed(u, [(0, 0), (0.3, 0), (0.45, 1), (0.6, 0)]) / _DEG
    pose.add(f"{s}Arm", "flex", 50 * a * strike * _DEG)
    pose.add(f"{s}Arm", "abd", -10 * strike * _DEG)
    pose.add(f"{s}ForeArm", "flex", -110 * strike * _DEG)
    turn = -20 if s == "Left" else 20
    pose.add("Spine1", "twist", turn * a * strike * _DEG)
    for side in ("Left", "Right"):
        pose.add(f"{side}Leg", "flex", 15 * _DEG)
        pose.add(f"{side}UpLeg", "flex", 10 * _DEG)
    return _in_place(prog)


def _bow(prog: _Program, pose: _Pose) -> tuple[np.ndarray, np.ndarray]:
    """Bow: hips, spine and neck flex forward and return (a 3.5 s cycle)."""
    a = prog.amp
    u = prog.cycle(3.5)
    down = _keyed(u, [(0, 0), (0.15, 0), (0.45, 1), (0.6, 1), (0.9, 0)]) / _DEG
    pose.add("Hips", "flex", 25 * a * down * _DEG)
    for side in ("Left", "Right"):
        pose.add(f"{side}UpLeg", "flex", 25 * a * down * _DEG)
        pose.add(f"{side}Arm", "flex", 12 * down * _DEG)
    pose.add("Spine", "flex", 18 * a * down * _DEG)
    pose.add("Spine1", "flex", 15 * a * down * _DEG)
    pose.add("Neck", "flex", 12 * down * _DEG)
    return _in_place(prog)


def _raise_hand(prog: _Program, pose: _Pose) -> tuple[np.ndarray, np.ndarray]:
    """Raise a hand: the active arm goes up overhead and down (a 4 s cycle)."""
    a, s = prog.amp, prog.side
    u = prog.cycle(4.0)
    up = _keyed(u, [(0, 0), (0.2, 0), (0.4, 1), (0.7, 1), (0.9, 0)]) / _DEG
    pose.add(f"{s}Arm", "flex", 165 * a * up * _DEG)
    pose.add(f"{s}Arm", "abd", 12 * up * _DEG)
    pose.add(f"{s}ForeArm", "flex", (12 - 8 * up) * _DEG)
    pose.add("Neck", "flex", -10 * up * _DEG)
    pose.add("Spine1", "abd", (-6 if s == "Left" else 6) * up * _DEG)
    return _in_place(prog)


def _turn(prog: _Program, pose: _Pose) -> tuple[np.ndarray, np.ndarray]:
    """Turn on the spot by 130 +- 50 degrees, stepping, the head leading by 0.3 s."""
    a, s = prog.amp, prog.side
    total = (130 + 50 * (a - 1.0) / 0.3) * _DEG * (1.0 if s == "Left" else -1.0)
    duration = prog.t[-1] if prog.t[-1] > 0 else 1.0
    x = np.clip(prog.t / duration, 0.0, 1.0)
    yaw = total * (3 * x**2 - 2 * x**3)  # smoothstep
    pose.add("Hips", "twist", yaw)
    step = 2 * np.pi * 1.8 * prog.speed * prog.t + prog.phase
    envelope = np.sin(np.pi * x)
    for side, shift in (("Left", 0.0), ("Right", np.pi)):
        lift_leg = np.maximum(0.0, np.sin(step + shift)) * envelope
        pose.add(f"{side}UpLeg", "flex", 25 * a * lift_leg * _DEG)
        pose.add(f"{side}Leg", "flex", (5 + 45 * a * lift_leg) * _DEG)
        pose.add(f"{side}Arm", "abd", 8 * _DEG)
        pose.add(f"{side}ForeArm", "flex", 20 * _DEG)
    lead = np.clip((prog.t + 0.3) / duration, 0.0, 1.0)  # the head looks 0.3 s ahead
    pose.add("Neck", "twist", 0.5 * (total * (3 * lead**2 - 2 * lead**3) - yaw))
    return _in_place(prog)


#: A motion program fills ``pose`` with one kind's joint angles (radians) over ``prog.t`` and
#: returns the forward travel (m) and the lift of the root (m) per frame.
_KindProgram = Callable[[_Program, _Pose], tuple[np.ndarray, np.ndarray]]

#: Motion kind -> its program; the keys are :data:`MOTION_KINDS`, in order.
_PROGRAMS: dict[str, _KindProgram] = {
    "walk": _walk,
    "run": _run,
    "jump": _jump,
    "squat": _squat,
    "kick": _kick,
    "wave": _wave,
    "punch": _punch,
    "bow": _bow,
    "raise_hand": _raise_hand,
    "turn": _turn,
}
if tuple(_PROGRAMS) != MOTION_KINDS:  # pragma: no cover - a kind added to one list only
    raise ImportError(f"motion programs {tuple(_PROGRAMS)} differ from MOTION_KINDS {MOTION_KINDS}")


# --------------------------------------------------------------------------------------------
# Generation


def generate(
    kind: str,
    *,
    seed: int = 0,
    fps: float = 30.0,
    n_frames: int | None = None,
    body_height_m: float = 1.75,
    speed: float = 1.0,
    noise: float = 0.0,
    style: float = 0.0,
    side: str | None = None,
    proportion_jitter: float = 0.04,
) -> SyntheticMotion:
    """Generate one procedural motion.

    Parameters
    ----------
    kind : str
        One of :data:`MOTION_KINDS`.
    seed : int, default 0
        Seed of every random choice (phase, heading, start position, proportions, noise, side).
    fps : float, default 30
        Frame rate.
    n_frames : int, optional
        Number of frames; by default the kind's natural duration (3-4 s) times ``fps``.
    body_height_m : float, default 1.75
        Standing height in metres.
    speed : float, default 1.0
        Tempo multiplier (0.3-3): cycles per second and walking speed scale with it.
    noise : float, default 0.0
        Standard deviation, in radians, of a smooth random perturbation added to every joint
        angle (0.02-0.05 looks like natural variation).
    style : float, default 0.0
        Amplitude in [-1, 1]: the motion's angles are scaled by ``1 + 0.3 * style``.
    side : {"Left", "Right"}, optional
        Active hand or foot of one-sided motions (kick, wave, punch, raise_hand; the direction of
        a turn); drawn from ``seed`` when not given.
    proportion_jitter : float, default 0.04
        Standard deviation of the random torso, arm, leg and shoulder-width factors.

    Returns
    -------
    SyntheticMotion
        The motion; deterministic for equal arguments.
    """
    if kind not in MOTION_KINDS:
        raise ValueError(f"kind={kind!r}: expected one of {MOTION_KINDS}")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps={fps} must be > 0")
    if not 0.3 <= speed <= 3.0:
        raise ValueError(f"speed={speed} is outside [0.3, 3]")
    if not -1.0 <= style <= 1.0:
        raise ValueError(f"style={style} is outside [-1, 1]")
    if not 0.0 <= noise <= 0.5:
        raise ValueError(f"noise={noise} is outside [0, 0.5] radians")
    if side not in (None, "Left", "Right"):
        raise ValueError(f"side={side!r}: expected 'Left', 'Right' or None")
    if n_frames is None:
        n_frames = max(2, round(_DURATION_S[kind] * fps))
    if n_frames < 1:
        raise ValueError(f"n_frames={n_frames} must be >= 1")

    rng = np.random.default_rng(seed)
    jitter = np.clip(1.0 + proportion_jitter * rng.standard_normal(4), 0.8, 1.2)
    proportions = dict(zip(("torso", "arms", "legs", "shoulders"), jitter.tolist(), strict=True))
    skeleton = make_skeleton(body_height_m, proportions)
    phase = float(rng.uniform(0, 2 * np.pi))
    heading = float(rng.uniform(-np.pi, np.pi))
    start = rng.uniform(-2.0, 2.0, size=2)
    drawn_side = "Left" if rng.random() < 0.5 else "Right"
    side = side or drawn_side
    t = np.arange(n_frames) / fps
    prog = _Program(t, speed, 1.0 + 0.3 * style, phase, side, body_height_m)
    pose = _Pose(n_frames)
    travel, lift = _PROGRAMS[kind](prog, pose)
    rotations = pose.matrices()  # (n_frames, n_joints, 3, 3)
    if noise > 0:
        sigma = max(1.0, 0.12 * fps)
        wiggle = gaussian_filter1d(rng.standard_normal((n_frames, len(JOINT_NAMES), 3)), sigma, 0)
        spread = wiggle.std() if n_frames > 1 and wiggle.std() > 0 else 1.0
        wiggle *= noise / spread
        rotations = rotations @ Rotation.from_rotvec(wiggle.reshape(-1, 3)).as_matrix().reshape(
            n_frames, len(JOINT_NAMES), 3, 3
        )
    yaw = _axis_matrices("y", np.full(n_frames, heading))
    rotations[:, 0] = yaw @ rotations[:, 0]
    forward = np.array([np.sin(heading), 0.0, np.cos(heading)])
    root = np.zeros((n_frames, 3))
    root[:, [0, 2]] = start
    root += travel[:, None] * forward
    # Feet on the ground: lower the root so that the lowest foot point touches y = 0 (plus lift).
    root[:, 1] = skeleton.offsets[0, 1]
    probe = SyntheticMotion(kind, skeleton, rotations, root, float(fps))
    pos, rot = probe._fk
    ankle_height = skeleton.offsets[
        [_J[n] for n in ("Hips", "LeftUpLeg", "LeftLeg", "LeftFoot")], 1
    ]
    heel = np.array([0.0, -ankle_height.sum(), -0.02 * body_height_m])  # sole under the ankle
    feet = [pos[:, _J[f"{foot}ToeBase"], 1] for foot in ("Left", "Right")]
    feet += [probe.end_site_positions()[:, i, 1] for i in (3, 4)]  # toe tips
    for foot in ("Left", "Right"):
        j = _J[f"{foot}Foot"]
        feet.append(pos[:, j, 1] + (rot[:, j] @ heel)[:, 1])
    ground = np.min(feet, axis=0)
    root[:, 1] += lift - ground
    params = {
        "seed": seed, "kind": kind, "fps": float(fps), "body_height_m": float(body_height_m),
        "speed": float(speed), "style": float(style), "noise": float(noise), "side": side,
        "phase": phase, "heading": heading, "proportions": proportions,
    }  # fmt: skip
    return SyntheticMotion(kind, skeleton, rotations, root, float(fps), params)


def generate_dataset(
    n_per_class: int,
    kinds: Sequence[str] = MOTION_KINDS,
    seed: int = 0,
    *,
    fps: float = 30.0,
    n_frames: int | None = None,
    height_range_m: tuple[float, float] = (1.5, 1.95),
    speed_range: tuple[float, float] = (0.75, 1.35),
    noise_range: tuple[float, float] = (0.0, 0.04),
) -> list[SyntheticMotion]:
    """Generate a labelled library: ``n_per_class`` varied instances of each kind.

    Parameters
    ----------
    n_per_class : int
        Instances per kind.
    kinds : sequence of str, default MOTION_KINDS
        The classes.
    seed : int, default 0
        Seed of the whole library; instance seeds are spawned from it.
    fps : float, default 30
        Frame rate of every clip.
    n_frames : int, optional
        Frames per clip; by default each kind's natural duration.
    height_range_m, speed_range, noise_range : tuple of float
        Uniform ranges of body height (metres), tempo and angle noise (radians); ``style`` is
        uniform in [-1, 1], the side and proportions are drawn per instance.

    Returns
    -------
    list of SyntheticMotion
        Ordered by kind, then instance; ``motion.kind`` is the label.
    """
    if n_per_class < 1:
        raise ValueError(f"n_per_class={n_per_class} must be >= 1")
    unknown = [k for k in kinds if k not in MOTION_KINDS]
    if unknown:
        raise ValueError(f"unknown kinds {unknown}; expected some of {MOTION_KINDS}")
    children = np.random.SeedSequence(seed).spawn(len(kinds) * n_per_class)
    library = []
    for i, kind in enumerate(kinds):
        for k in range(n_per_class):
            child = children[i * n_per_class + k]
            rng = np.random.default_rng(child)
            library.append(
                generate(
                    kind,
                    seed=int(child.generate_state(1)[0]),
                    fps=fps,
                    n_frames=n_frames,
                    body_height_m=float(rng.uniform(*height_range_m)),
                    speed=float(rng.uniform(*speed_range)),
                    noise=float(rng.uniform(*noise_range)),
                    style=float(rng.uniform(-1.0, 1.0)),
                )
            )
    return library
