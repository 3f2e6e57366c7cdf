"""Fixtures and builders for the text-format parser tests (BVH, ASF/AMC, sniffing, mapping).

Shared by the tests of this folder (imported from here, never from the conftest)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[2] / "data"


TINY_BVH = (DATA / "tiny.bvh").read_bytes()


TINY_ASF = (DATA / "tiny.asf").read_bytes()


TINY_AMC = (DATA / "tiny.amc").read_bytes()


BANDAI_DASH = "bandai_namco/dash/dataset-1_dash_normal_001.bvh"


HDM05_SQUAT = "hdm05/squat/HDM_bd_squat1Reps_001_120.amc"


HDM05_SQUAT_ASF = "hdm05/asf/HDM_bd.asf"


@dataclass
class BVHJoint:
    """One joint of a generated BVH skeleton."""

    name: str
    parent: int
    offset: tuple[float, float, float]
    channels: tuple[str, ...]
    end_site: tuple[float, float, float] | None = None


def bvh_text(joints: list[BVHJoint], values: np.ndarray, frame_time: float = 1 / 30) -> str:
    """Write a BVH file; ``values`` has shape (n_frames, total channels) in file order."""
    children: dict[int, list[int]] = {}
    for j, joint in enumerate(joints):
        children.setdefault(joint.parent, []).append(j)
    out = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        joint = joints[j]
        pad = "  " * depth
        out.append(f"{pad}{'ROOT' if joint.parent < 0 else 'JOINT'} {joint.name}")
        out.append(f"{pad}{{")
        out.append(f"{pad}  OFFSET {' '.join(repr(float(v)) for v in joint.offset)}")
        out.append(f"{pad}  CHANNELS {len(joint.channels)} {' '.join(joint.channels)}".rstrip())
        for kid in children.get(j, []):
            emit(kid, depth + 1)
        if joint.end_site is not None:
            out.append(f"{pad}  End Site")
            out.append(f"{pad}  {{")
            out.append(f"{pad}    OFFSET {' '.join(repr(float(v)) for v in joint.end_site)}")
            out.append(f"{pad}  }}")
        out.append(f"{pad}}}")

    for root in children.get(-1, []):
        emit(root, 0)
    out.append("MOTION")
    out.append(f"Frames: {values.shape[0]}")
    out.append(f"Frame Time: {frame_time!r}")
    out.extend(" ".join(repr(float(v)) for v in row) for row in values)
    return "\n".join(out) + "\n"


ROT_XYZ = ("Xrotation", "Yrotation", "Zrotation")


ROOT6 = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")


# A full body in centimetres, Y-up, facing +z (the person's left is +x), as generic parts:
# (key, parent key, offset). Naming schemes below give each key its name in one convention.
BODY = [
    ("hips", None, (0.0, 95.0, 0.0)),
    ("spine", "hips", (0.0, 10.0, 0.0)),
    ("chest", "spine", (0.0, 25.0, 0.0)),
    ("neck", "chest", (0.0, 15.0, 0.0)),
    ("head", "neck", (0.0, 10.0, 0.0)),
    ("lclav", "chest", (4.0, 12.0, 0.0)),
    ("lsho", "lclav", (14.0, 0.0, 0.0)),
    ("lelb", "lsho", (28.0, 0.0, 0.0)),
    ("lwri", "lelb", (25.0, 0.0, 0.0)),
    ("rclav", "chest", (-4.0, 12.0, 0.0)),
    ("rsho", "rclav", (-14.0, 0.0, 0.0)),
    ("relb", "rsho", (-28.0, 0.0, 0.0)),
    ("rwri", "relb", (-25.0, 0.0, 0.0)),
    ("lhip", "hips", (10.0, -5.0, 0.0)),
    ("lknee", "lhip", (0.0, -42.0, 0.0)),
    ("lank", "lknee", (0.0, -42.0, 0.0)),
    ("ltoe", "lank", (0.0, -6.0, 12.0)),
    ("rhip", "hips", (-10.0, -5.0, 0.0)),
    ("rknee", "rhip", (0.0, -42.0, 0.0)),
    ("rank", "rknee", (0.0, -42.0, 0.0)),
    ("rtoe", "rank", (0.0, -6.0, 12.0)),
]


_BODY_CANONICAL = ("root", None, None, "neck", "head", None, "lsho", "lelb", "lwri", None, "rsho",
                   "relb", "rwri", "lhip", "lknee", "lank", None, "rhip", "rknee", "rank",
                   None)  # fmt: skip


NAMINGS: dict[str, dict[str, str]] = {
    "mixamo": {
        "hips": "mixamorig:Hips", "spine": "mixamorig:Spine", "chest": "mixamorig:Spine1",
        "neck": "mixamorig:Neck", "head": "mixamorig:Head", "lclav": "mixamorig:LeftShoulder",
        "lsho": "mixamorig:LeftArm", "lelb": "mixamorig:LeftForeArm",
        "lwri": "mixamorig:LeftHand", "rclav": "mixamorig:RightShoulder",
        "rsho": "mixamorig:RightArm", "relb": "mixamorig:RightForeArm",
        "rwri": "mixamorig:RightHand", "lhip": "mixamorig:LeftUpLeg", "lknee": "mixamorig:LeftLeg",
        "lank": "mixamorig:LeftFoot", "ltoe": "mixamorig:LeftToeBase",
        "rhip": "mixamorig:RightUpLeg", "rknee": "mixamorig:RightLeg",
        "rank": "mixamorig:RightFoot", "rtoe": "mixamorig:RightToeBase",
    },
    "daz": {
        "hips": "hip", "spine": "abdomen", "chest": "chest", "neck": "neck", "head": "head",
        "lclav": "lCollar", "lsho": "lShldr", "lelb": "lForeArm", "lwri": "lHand",
        "rclav": "rCollar", "rsho": "rShldr", "relb": "rForeArm", "rwri": "rHand",
        "lhip": "lThigh", "lknee": "lShin", "lank": "lFoot", "ltoe": "lToe",
        "rhip": "rThigh", "rknee": "rShin", "rank": "rFoot", "rtoe": "rToe",
    },
    "biovision": {
        "hips": "Hips", "spine": "Spine", "chest": "Chest", "neck": "Neck", "head": "Head",
        "lclav": "LeftCollar", "lsho": "LeftShoulder", "lelb": "LeftElbow", "lwri": "LeftWrist",
        "rclav": "RightCollar", "rsho": "RightShoulder", "relb": "RightElbow",
        "rwri": "RightWrist", "lhip": "LeftHip", "lknee": "LeftKnee", "lank": "LeftAnkle",
        "ltoe": "LeftToe", "rhip": "RightHip", "rknee": "RightKnee", "rank": "RightAnkle",
        "rtoe": "RightToe",
    },
    "bandai": {
        "hips": "Hips", "spine": "Spine", "chest": "Chest", "neck": "Neck", "head": "Head",
        "lclav": "Shoulder_L", "lsho": "UpperArm_L", "lelb": "LowerArm_L", "lwri": "Hand_L",
        "rclav": "Shoulder_R", "rsho": "UpperArm_R", "relb": "LowerArm_R", "rwri": "Hand_R",
        "lhip": "UpperLeg_L", "lknee": "LowerLeg_L", "lank": "Foot_L", "ltoe": "Toes_L",
        "rhip": "UpperLeg_R", "rknee": "LowerLeg_R", "rank": "Foot_R", "rtoe": "Toes_R",
    },
}  # fmt: skip


def body_joints(naming: str) -> list[BVHJoint]:
    """The generated full body in one naming convention (root 6 channels, others 3)."""
    names = NAMINGS[naming]
    keys = [k for k, _, _ in BODY]
    joints = []
    for key, parent, offset in BODY:
        channels = ROOT6 if parent is None else ("Zrotation", "Xrotation", "Yrotation")
        end = (0.0, 10.0, 0.0) if key == "head" else None
        joints.append(
            BVHJoint(
                names[key], -1 if parent is None else keys.index(parent), offset, channels, end
            )
        )
    return joints


def expected_body_mapping(naming: str) -> dict[str, str]:
    """Canonical name -> source name the mapper must find for a generated body."""
    names = NAMINGS[naming]
    return {
        canonical: names[key]
        for (key, _, _), canonical in zip(BODY, _BODY_CANONICAL, strict=True)
        if canonical is not None
    }


def body_bvh(naming: str, n_frames: int = 4, seed: int = 0) -> bytes:
    """A small random-motion clip of the generated body, as BVH bytes."""
    rng = np.random.default_rng(seed)
    joints = body_joints(naming)
    n_channels = sum(len(j.channels) for j in joints)
    values = rng.uniform(-20.0, 20.0, size=(n_frames, n_channels))
    values[:, :3] = [0.0, 95.0, 0.0] + rng.normal(scale=2.0, size=(n_frames, 3))
    return bvh_text(joints, values).encode()
